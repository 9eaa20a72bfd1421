//! Faults as they happen: kills at full speed, late in long streams, two at
//! once; run directories used twice; a full disk; a dead launcher; hostile
//! live input. One test per case of issue 9's table; each checks every
//! recorded frame, or that the run fails naming what was lost.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::support::*;

const LONG: Duration = Duration::from_secs(120);

fn restarts(m: &serde_json::Value, name: &str) -> u64 {
    m["processes"].as_array().unwrap().iter().find(|p| p["name"] == name).unwrap()["restarts"].as_u64().unwrap()
}

fn counter(m: &serde_json::Value, stage: &str, key: &str) -> u64 {
    let s = m["stages"].as_array().unwrap().iter().find(|s| s["name"] == stage).unwrap();
    s["report"]["counters"][key].as_u64().unwrap_or_else(|| panic!("no counter {key} in {s}"))
}

/// Kills the processes `victims` once `dir` holds `after_rows` rows, then
/// checks the run ends with 0 and every listed stream is exactly 0..n.
fn kill_at_full_speed(frames: u64, victims: &[(&str, &str)], watch: &str, after_rows: u64, check: &[&str]) {
    let tmp = tempfile::tempdir().unwrap();
    let record: Vec<&str> = ["raw", "p3"]
        .into_iter()
        .chain(check.iter().copied())
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    let p = pipeline(tmp.path(), "chain", &chain(frames, 3, &record, ""));
    let mut run = Run::start(&p, &tmp.path().join("run"), &[]);
    wait_for_rows(&tmp.path().join("run").join(watch), after_rows, LONG);
    for (flag, name) in victims {
        kill9(run.pid(flag, name).unwrap_or_else(|| panic!("{name} is not running")));
    }
    let rc = run.wait(LONG);
    assert_eq!(rc, Some(0), "{}", run.log());
    let m = run.manifest();
    assert_eq!(m["status"], "complete", "{m}");
    for (flag, name) in victims {
        let proc_name = if *flag == "--record" { format!("record:{name}") } else { name.to_string() };
        assert!(restarts(&m, &proc_name) >= 1, "{name} was restarted: {m}");
    }
    for s in record {
        check_test_signal(&run.out.join(s), frames).unwrap();
    }
}

#[test]
fn kill9_of_a_middle_stage_at_full_speed_loses_nothing() {
    kill_at_full_speed(3_000_000, &[("--stage", "p2")], "p3", 600_000, &[]);
}

#[test]
fn kill9_of_a_recorder_at_full_speed_resumes_after_its_last_part() {
    kill_at_full_speed(3_000_000, &[("--record", "p3")], "p3", 600_000, &[]);
}

/// Processes killed again and again while they start, from the launch on
/// (a process killed while creating a stream's service left it half made,
/// and every later open failed with `HangsInCreation`): nothing is lost.
#[test]
fn processes_killed_as_they_restart_lose_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let n = 3_000_000;
    let p = pipeline(tmp.path(), "chain", &chain(n, 2, &["p1", "p2"], ""));
    // From the launch on: the first victims die while the run sets up.
    let mut run = Run::start(&p, &tmp.path().join("run"), &[]);
    let victims = [("--record", "p2"), ("--stage", "p1"), ("--record", "p1"), ("--stage", "p2")];
    for round in 0..12u64 {
        let (flag, name) = victims[(round % 4) as usize];
        let started = Instant::now();
        let pid = loop {
            if let Some(pid) = run.pid(flag, name) {
                break pid;
            }
            assert!(started.elapsed() < LONG, "{name} did not come back:\n{}", run.log());
            std::thread::sleep(Duration::from_micros(200));
        };
        kill9(pid);
        // The restart, killed again within its first milliseconds.
        let started = Instant::now();
        let pid2 = loop {
            match run.pid(flag, name) {
                Some(p) if p != pid => break p,
                _ if started.elapsed() > LONG => panic!("{name} was not restarted:\n{}", run.log()),
                _ => std::thread::sleep(Duration::from_micros(200)),
            }
        };
        std::thread::sleep(Duration::from_millis(round % 5));
        kill9(pid2);
    }
    assert_eq!(run.wait(LONG), Some(0), "{}", run.log());
    for s in ["p1", "p2"] {
        check_test_signal(&run.out.join(s), n).unwrap();
    }
}

/// A restarted process reads only its own stage's params again: a recorder
/// killed after another stage's input file went bad resumes all the same.
#[test]
fn a_restarted_recorder_does_not_recheck_other_stages_files() {
    let tmp = tempfile::tempdir().unwrap();
    let n = 2_000_000u64;
    let instrument = tmp.path().join("instrument.toml");
    std::fs::copy(repo("examples/scenarios/paper-instrument.toml"), &instrument).unwrap();
    let p = passport_survey(tmp.path(), n, &instrument);
    let mut run = Run::start(&p, &tmp.path().join("run"), &[]);
    wait_for_rows(&run.out.join("corrected"), 300_000, LONG);
    // `correct` has loaded it; the launch check would now refuse it.
    std::fs::write(&instrument, "not an instrument").unwrap();
    kill9(run.pid("--record", "corrected").unwrap());
    assert_eq!(run.wait(LONG), Some(0), "{}", run.log());
    assert_eq!(restarts(&run.manifest(), "record:corrected"), 1);
    check_passport_survey(&run.out.join("corrected"), n);
}

/// The last moments of a stage process: its work done, its report about to
/// be written or written, its producers not yet told that it read their
/// ends (each moment widened by `MAGPIPE_TEST_END_PAUSE_MS`). A kill there
/// once ended the run non-zero ("killed after its producers had ended") or
/// left a restart waiting for a producer that had gone.
#[test]
fn kill9_of_stages_that_finished_but_have_not_said_so_loses_nothing_and_ends_0() {
    let tmp = tempfile::tempdir().unwrap();
    let n = 300_000;
    let p = pipeline(tmp.path(), "chain", &chain(n, 2, &["p2"], ""));
    let mut run = Run::start_with_env(&p, &tmp.path().join("run"), &[], &[("MAGPIPE_TEST_END_PAUSE_MS", "1500")]);
    let report = |name: &str| run.out.join(".magpipe").join(format!("{name}.0.json"));
    let started = Instant::now();
    while !report("record_p2").exists() {
        assert!(started.elapsed() < LONG, "record:p2 wrote no report:\n{}", run.log());
        std::thread::sleep(Duration::from_millis(2));
    }
    // Report written, the end of `p2` not yet acknowledged.
    kill9(run.pid("--record", "p2").expect("record:p2 holds its acknowledgement"));
    // `p2` then hears of the end from the launcher and pauses before its report.
    std::thread::sleep(Duration::from_millis(400));
    assert!(!report("p2").exists(), "p2 is before its report");
    kill9(run.pid("--stage", "p2").expect("p2 is finishing"));
    assert_eq!(run.wait(LONG), Some(0), "{}", run.log());
    let m = run.manifest();
    assert_eq!(m["status"], "complete", "{m}");
    // The recorder was done: not restarted. `p2` was not: its restart replays
    // to nobody (its only consumer has every frame) and ends.
    assert_eq!((restarts(&m, "record:p2"), restarts(&m, "p2")), (0, 1), "{m}");
    check_test_signal(&run.out.join("p2"), n).unwrap();
}

#[test]
fn kill9_of_two_stages_at_once_at_full_speed_loses_nothing() {
    kill_at_full_speed(3_000_000, &[("--stage", "p1"), ("--stage", "p3")], "p3", 600_000, &["p1"]);
}

/// A filter and the recorder of its output killed together: the recorder
/// restarts at its last whole part, so the filter's restart must make
/// again what that part lacked from its input's replay alone (the input
/// kept only what was in flight: 458 752..=473 855 lost, `tests/integration/chaos.rs`).
#[test]
fn kill9_of_a_filter_and_the_recorder_of_its_output_at_once_loses_nothing() {
    kill_at_full_speed(3_000_000, &[("--stage", "p3"), ("--record", "p3")], "p3", 600_000, &[]);
}

/// The same one hop further up: two filters in a row and the recorder.
#[test]
fn kill9_of_two_filters_in_a_row_and_the_recorder_at_once_loses_nothing() {
    kill_at_full_speed(3_000_000, &[("--stage", "p2"), ("--stage", "p3"), ("--record", "p3")], "p3", 1_200_000, &[]);
}

/// test-signal of `n` frames → `correct` (passport level, `instrument`),
/// the corrected stream recorded.
fn passport_survey(dir: &Path, n: u64, instrument: &Path) -> std::path::PathBuf {
    let text = format!(
        "[pipeline]\nname = \"survey\"\nrecord = [\"corrected\"]\n\n[[stage]]\nname = \"source\"\nkind = \"test-signal\"\noutputs = [\"raw\"]\nparams = {{ frames = {n} }}\n\n[[stage]]\nname = \"correct\"\nkind = \"correct\"\ninputs = [\"raw\"]\noutputs = [\"corrected\"]\nparams = {{ level = \"passport\", instrument = \"{}\" }}\n",
        instrument.display()
    );
    pipeline(dir, "survey", &text)
}

/// The recording holds exactly what the passport correction makes of each
/// of the `n` test-signal frames, computed here.
fn check_passport_survey(dir: &Path, n: u64) {
    let inst =
        magpipe_schemas::instrument::Instrument::load(&repo("examples/scenarios/paper-instrument.toml")).unwrap();
    let correction = magpipe_correction::Correction::passport(&inst).unwrap();
    let expect = |seq| {
        let mut out = [magpipe_schemas::CorrectedFrame::default()];
        correction.apply_slice(&[magpipe_pipeline::kinds::test_signal::frame(seq)], &mut out);
        out[0]
    };
    check_stream(dir, n, expect).unwrap();
}

#[test]
fn kill9_of_correct_late_in_a_long_survey_loses_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let n = 2_000_000u64;
    let p = passport_survey(tmp.path(), n, &repo("examples/scenarios/paper-instrument.toml"));
    let mut run = Run::start(&p, &tmp.path().join("run"), &[]);
    wait_for_rows(&run.out.join("corrected"), 1_200_000, LONG);
    kill9(run.pid("--stage", "correct").unwrap());
    assert_eq!(run.wait(LONG), Some(0), "{}", run.log());
    assert_eq!(restarts(&run.manifest(), "correct"), 1);
    check_passport_survey(&run.out.join("corrected"), n);
}

/// Serves `lines` to the first client of `port`, `per_s` lines a second.
fn serve_lines(port: u16, lines: Vec<Vec<u8>>, per_s: f64) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let deadline = Instant::now() + Duration::from_secs(30);
        let mut sock = loop {
            match std::net::TcpStream::connect(("127.0.0.1", port)) {
                Ok(s) => break s,
                Err(_) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(20)),
                Err(e) => panic!("the acquire stage never listened: {e}"),
            }
        };
        let start = Instant::now();
        for (i, line) in lines.iter().enumerate() {
            if per_s > 0.0 {
                let due = Duration::from_secs_f64(i as f64 / per_s);
                if let Some(w) = due.checked_sub(start.elapsed()) {
                    std::thread::sleep(w);
                }
            }
            sock.write_all(line).unwrap();
        }
    })
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn signal_line(seq: u64) -> Vec<u8> {
    let mut s = magpipe_schemas::io::csv::frame_line(&magpipe_pipeline::kinds::test_signal::frame(seq));
    s.push('\n');
    s.into_bytes()
}

fn acquire_pipeline(dir: &Path, params: &str) -> std::path::PathBuf {
    pipeline(
        dir,
        "live",
        &format!(
            "[pipeline]\nname = \"live\"\nrecord = [\"raw\"]\n\n[[stage]]\nname = \"instrument\"\nkind = \"acquire\"\noutputs = [\"raw\"]\nparams = {{ {params} }}\n"
        ),
    )
}

#[test]
fn kill9_of_the_recorder_behind_acquire_at_1000_lines_per_s_loses_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let port = free_port();
    let p = acquire_pipeline(tmp.path(), &format!("listen = \"127.0.0.1:{port}\""));
    let mut run = Run::start(&p, &tmp.path().join("run"), &[]);
    let n = 5000;
    let writer = serve_lines(port, (0..n).map(signal_line).collect(), 1000.0);
    std::thread::sleep(Duration::from_millis(2500));
    kill9(run.pid("--record", "raw").unwrap());
    writer.join().unwrap();
    assert_eq!(run.wait(LONG), Some(0), "{}", run.log());
    assert_eq!(restarts(&run.manifest(), "record:raw"), 1);
    check_test_signal(&run.out.join("raw"), n).unwrap();
}

/// The calibration chain on the simulated bench session replayed at 100×,
/// with a replay buffer of 8 192 frames: the session (66 000 frames) is 8×
/// longer.
const SMALL_BUFFER: &str = "replay_frames = 8192\npart_rows = 3000";

/// Frames of the simulated bench session (`examples/scenarios/paper-bench.toml`).
const BENCH_FRAMES: u64 = 66_000;

/// Every row of every recorded stream of `run`, bit for bit the same as in `reference`.
fn same_recordings(run: &Path, reference: &Path, streams: &[&str]) {
    fn rows<R: magpipe_schemas::Record>(dir: &Path) -> Vec<R> {
        magpipe_pipeline::recorder::existing_parts(dir)
            .iter()
            .flat_map(|p| magpipe_schemas::io::parquet::read_parquet::<R>(p).unwrap().0)
            .collect()
    }
    fn same<R: magpipe_schemas::Record>(a: &Path, b: &Path, s: &str) {
        let (x, y) = (rows::<R>(a), rows::<R>(b));
        assert!(!y.is_empty(), "{s}: the reference recorded rows");
        assert_eq!(x.len(), y.len(), "{s}: rows recorded");
        assert!(x.iter().enumerate().all(|(i, r)| r.seq() == i as u64), "{s}: seq 0..n, each once");
        assert!(x.iter().zip(&y).all(|(a, b)| same_bits(a, b)), "{s}: the rows of an uninterrupted run");
    }
    for s in streams {
        let (a, b) = (run.join(s), reference.join(s));
        match *s {
            "raw" => same::<magpipe_schemas::RawFrame>(&a, &b, s),
            "precalibrated" => same::<magpipe_schemas::PrecalibratedFrame>(&a, &b, s),
            "precal" => same::<magpipe_schemas::PrecalRow>(&a, &b, s),
            "stops" => same::<magpipe_schemas::StopRow>(&a, &b, s),
            "base" => same::<magpipe_schemas::BaseRow>(&a, &b, s),
            "pose" => same::<magpipe_schemas::PoseRow>(&a, &b, s),
            other => panic!("no stream {other}"),
        }
    }
}

/// Runs the chain, kills `victims` once `watch` holds `after_rows` rows, and
/// returns the run directory once it has ended with 0.
fn kill_in_the_chain(dir: &Path, session: &Path, victims: &[(&str, &str)], watch: &str, after_rows: u64) -> PathBuf {
    let p = pipeline(dir, "bench", &calibration_chain(session, Some(100.0), &CHAIN_STREAMS, SMALL_BUFFER, None));
    let mut run = Run::start(&p, &dir.join("run"), &[]);
    wait_for_rows(&run.out.join(watch), after_rows, LONG);
    for (flag, name) in victims {
        kill9(run.pid(flag, name).unwrap_or_else(|| panic!("{name} is not running")));
    }
    assert_eq!(run.wait(LONG), Some(0), "{}", run.log());
    let m = run.manifest();
    assert_eq!(m["status"], "complete", "{m}");
    for (flag, name) in victims {
        let proc_name = if *flag == "--record" { format!("record:{name}") } else { name.to_string() };
        assert!(restarts(&m, &proc_name) >= 1, "{name} was restarted: {m}");
    }
    run.out.clone()
}

/// Past 4× the replay buffer: the stream's start is long gone from it.
const LATE: u64 = 40_000;

#[test]
fn kill9_of_each_calibration_stage_late_gives_the_uninterrupted_calibration() {
    let tmp = tempfile::tempdir().unwrap();
    let session = simulate_session(tmp.path());
    let library = library_calibration(&session, &repo("examples/scenarios/paper-instrument.toml"));
    let reference = tmp.path().join("reference");
    std::fs::create_dir(&reference).unwrap();
    let p = pipeline(&reference, "bench", &calibration_chain(&session, None, &CHAIN_STREAMS, SMALL_BUFFER, None));
    let mut run = Run::start(&p, &reference.join("run"), &[]);
    assert_eq!(run.wait(LONG), Some(0), "{}", run.log());
    for (victim, watch) in [("precal", "raw"), ("base-locator", "precalibrated"), ("relative-pose", "precalibrated")] {
        let dir = tmp.path().join(victim);
        std::fs::create_dir(&dir).unwrap();
        let out = kill_in_the_chain(&dir, &session, &[("--stage", victim)], watch, LATE);
        // The restarted process saw its whole input: read back, then replayed.
        let m = manifest(&out);
        let s = m["stages"].as_array().unwrap().iter().find(|s| s["name"] == victim).unwrap();
        assert!(s["report"]["frames_in"].as_u64().unwrap() >= BENCH_FRAMES, "{victim}: {s}");
        assert_eq!(
            calibration_values(&out.join("calibration.toml")),
            library,
            "{victim} killed: the library's calibration"
        );
        same_recordings(&out, &run.out, &CHAIN_STREAMS);
    }
}

/// The same at full speed, two calibration stages killed at once: the
/// default session at 1 kHz (660 000 frames, 80× the replay buffer),
/// replayed as fast as it goes, `precal` and `relative-pose` killed
/// together once 300 000 pre-calibrated frames are recorded.
#[test]
fn kill9_of_two_calibration_stages_at_once_at_full_speed_gives_the_library_calibration() {
    let tmp = tempfile::tempdir().unwrap();
    let scenario = std::fs::read_to_string(repo("examples/scenarios/paper-bench.toml"))
        .unwrap()
        .replace("rate_hz = 100.0", "rate_hz = 1000.0")
        .replace(
            "instrument = \"paper-instrument.toml\"",
            &format!("instrument = \"{}\"", repo("examples/scenarios/paper-instrument.toml").display()),
        );
    let scenario_path = tmp.path().join("bench-1khz.toml");
    std::fs::write(&scenario_path, scenario).unwrap();
    let session = tmp.path().join("session");
    let sim = std::process::Command::new(exe())
        .arg("simulate")
        .arg(&scenario_path)
        .arg("--out")
        .arg(&session)
        .output()
        .unwrap();
    assert!(sim.status.success(), "{}", String::from_utf8_lossy(&sim.stderr));
    let library = library_calibration(&session, &repo("examples/scenarios/paper-instrument.toml"));
    let p = pipeline(tmp.path(), "bench", &calibration_chain(&session, None, &CHAIN_STREAMS, SMALL_BUFFER, None));
    let mut run = Run::start(&p, &tmp.path().join("run"), &[]);
    wait_for_rows(&run.out.join("precalibrated"), 300_000, LONG);
    let victims = ["precal", "relative-pose"];
    let pids: Vec<i32> = victims.iter().map(|v| run.pid("--stage", v).unwrap_or_else(|| panic!("{v} runs"))).collect();
    pids.into_iter().for_each(kill9);
    assert_eq!(run.wait(LONG), Some(0), "{}", run.log());
    let m = run.manifest();
    assert_eq!(m["status"], "complete", "{m}");
    for v in victims {
        assert!(restarts(&m, v) >= 1, "{v} was restarted: {m}");
    }
    assert_eq!(calibration_values(&run.out.join("calibration.toml")), library, "the library's calibration");
    // Every frame of the session once in both frame streams.
    let sent = magpipe_schemas::io::parquet::row_count(&session.join("raw.parquet")).unwrap();
    assert!(sent >= 600_000, "{sent}");
    for s in ["raw", "precalibrated"] {
        let r = &m["streams"][s];
        assert_eq!(
            (r["frames"].as_u64(), r["first_seq"].as_u64(), r["last_seq"].as_u64()),
            (Some(sent), Some(0), Some(sent - 1)),
            "{s}: {r}"
        );
        assert!(r["gaps"] == 0 && r["duplicates"] == 0 && r["out_of_order"] == 0, "{s}: {r}");
    }
}

#[test]
fn kill9_of_every_intermediate_recorder_late_records_every_row_once() {
    let tmp = tempfile::tempdir().unwrap();
    let session = simulate_session(tmp.path());
    let reference = tmp.path().join("reference");
    std::fs::create_dir(&reference).unwrap();
    let p = pipeline(&reference, "bench", &calibration_chain(&session, None, &CHAIN_STREAMS, SMALL_BUFFER, None));
    let mut run = Run::start(&p, &reference.join("run"), &[]);
    assert_eq!(run.wait(LONG), Some(0), "{}", run.log());
    let victims: Vec<(&str, &str)> = CHAIN_STREAMS[1..].iter().map(|s| ("--record", *s)).collect();
    let out = kill_in_the_chain(tmp.path(), &session, &victims, "precalibrated", LATE);
    same_recordings(&out, &run.out, &CHAIN_STREAMS);
}

#[test]
fn kill9_of_precal_late_without_a_recording_of_its_input_stops_the_run_naming_the_lost_range() {
    let tmp = tempfile::tempdir().unwrap();
    let session = simulate_session(tmp.path());
    let record = &CHAIN_STREAMS[1..];
    let p = pipeline(tmp.path(), "bench", &calibration_chain(&session, Some(100.0), record, SMALL_BUFFER, None));
    let mut run = Run::start(&p, &tmp.path().join("run"), &[]);
    wait_for_rows(&run.out.join("precalibrated"), LATE, LONG);
    kill9(run.pid("--stage", "precal").unwrap());
    let rc = run.wait(LONG);
    let log = run.log();
    assert_eq!(rc, Some(1), "{log}");
    assert!(log.contains("stream `raw/precal`: frames seq 0..="), "the lost range is named: {log}");
    assert!(log.contains("record the stream"), "what to do is said: {log}");
    assert!(!run.out.join("calibration.toml").exists(), "no calibration from part of a session");
    let m = run.manifest();
    assert_eq!(m["status"], "failed");
    assert!(m["problems"].to_string().contains("frames seq 0..="), "{m}");
}

#[test]
fn a_second_run_into_a_directory_in_use_is_refused_and_the_first_is_intact() {
    let tmp = tempfile::tempdir().unwrap();
    let n = 60_000;
    let text = chain(n, 1, &["raw", "p1"], "")
        .replace(&format!("frames = {n} }}"), &format!("frames = {n}, rate_hz = 20000 }}"));
    let p = pipeline(tmp.path(), "chain", &text);
    let out = tmp.path().join("run");
    let mut first = Run::start(&p, &out, &[]);
    wait_for_rows(&out.join("raw"), 1, LONG);
    let second = std::process::Command::new(exe()).arg("run").arg(&p).arg("--out").arg(&out).output().unwrap();
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(!second.status.success() && err.contains("in use by another magpipe run"), "{err}");
    assert_eq!(first.wait(LONG), Some(0), "{}", first.log());
    check_test_signal(&out.join("p1"), n).unwrap();
    check_test_signal(&out.join("raw"), n).unwrap();
}

#[test]
fn a_finished_run_directory_is_refused_unless_replaced() {
    let tmp = tempfile::tempdir().unwrap();
    let p = pipeline(tmp.path(), "chain", &chain(50_000, 1, &["p1"], ""));
    let out = tmp.path().join("run");
    assert_eq!(Run::start(&p, &out, &[]).wait(LONG), Some(0));
    let before = std::fs::read_to_string(out.join("manifest.json")).unwrap();
    let again = std::process::Command::new(exe()).arg("run").arg(&p).arg("--out").arg(&out).output().unwrap();
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(!again.status.success() && err.contains("holds a finished run") && err.contains("--replace"), "{err}");
    assert_eq!(std::fs::read_to_string(out.join("manifest.json")).unwrap(), before, "the finished run is untouched");
    let p2 = pipeline(tmp.path(), "chain2", &chain(30_000, 1, &["p1"], ""));
    let mut replaced = Run::start(&p2, &out, &["--replace"]);
    assert_eq!(replaced.wait(LONG), Some(0), "{}", replaced.log());
    check_test_signal(&out.join("p1"), 30_000).unwrap();
    // A directory of the user's own files is never replaced.
    let mine = tmp.path().join("mine");
    std::fs::create_dir_all(&mine).unwrap();
    std::fs::write(mine.join("notes.csv"), "keep me").unwrap();
    let r = std::process::Command::new(exe())
        .arg("run")
        .arg(&p2)
        .arg("--out")
        .arg(&mine)
        .arg("--replace")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(!r.status.success() && err.contains("not a magpipe run (notes.csv)"), "{err}");
    assert_eq!(std::fs::read_to_string(mine.join("notes.csv")).unwrap(), "keep me");
}

/// A small filesystem of our own (tests run as root, as CI does).
struct SmallDisk(std::path::PathBuf);

impl SmallDisk {
    fn mount(dir: &Path, size: &str) -> Self {
        std::fs::create_dir_all(dir).unwrap();
        let st = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir)
            .status();
        assert!(
            st.is_ok_and(|s| s.success()),
            "this test needs `mount -t tmpfs` (root): it checks a full disk for real"
        );
        Self(dir.into())
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

#[test]
fn a_full_disk_stops_the_run_once_naming_the_path_with_every_part_readable() {
    let tmp = tempfile::tempdir().unwrap();
    let disk = SmallDisk::mount(&tmp.path().join("disk"), "4m");
    let p = pipeline(tmp.path(), "chain", &chain(3_000_000, 1, &["p1"], "part_rows = 20000"));
    let out = disk.0.join("run");
    let mut run = Run::start(&p, &out, &[]);
    let rc = run.wait(LONG);
    let log = run.log();
    assert_eq!(rc, Some(1), "{log}");
    assert!(log.contains("No space left on device") && log.contains("part-"), "the error names the file: {log}");
    assert!(!log.contains("restarting"), "a full disk is not restarted: {log}");
    assert_eq!(log.matches("No space left on device").count(), 1, "said once: {log}");
    let m = run.manifest();
    assert_eq!(m["status"], "failed");
    let dir = out.join("p1");
    assert!(std::fs::read_dir(&dir).unwrap().flatten().all(|e| !e.file_name().to_string_lossy().ends_with(".partial")));
    let parts = magpipe_pipeline::recorder::existing_parts(&dir);
    assert!(!parts.is_empty());
    let mut next = 0;
    for part in parts {
        for f in magpipe_schemas::io::parquet::read_parquet::<magpipe_schemas::RawFrame>(&part).unwrap().0 {
            assert_eq!(f.seq, next);
            next += 1;
        }
    }
}

#[test]
fn a_run_whose_launcher_was_killed_is_finalised_by_recover_or_the_next_run() {
    let tmp = tempfile::tempdir().unwrap();
    let text = chain(1_000_000, 1, &["p1"], "").replace("frames = 1000000 }", "frames = 1000000, rate_hz = 20000 }");
    let p = pipeline(tmp.path(), "chain", &text);
    for (i, how) in ["recover", "run"].iter().enumerate() {
        let out = tmp.path().join(format!("run{i}"));
        let mut run = Run::start(&p, &out, &[]);
        wait_for_rows(&out.join("p1"), 1, LONG);
        run.child.kill().unwrap(); // SIGKILL of the launcher
        run.child.wait().unwrap();
        let deadline = Instant::now() + Duration::from_secs(30);
        while run.pid("--stage", "p1").is_some() || run.pid("--record", "p1").is_some() {
            assert!(Instant::now() < deadline, "stages of a dead launcher are still running");
            std::thread::sleep(Duration::from_millis(50));
        }
        assert!(!out.join("manifest.json").exists());
        let cmd = match *how {
            "recover" => std::process::Command::new(exe()).arg("recover").arg(&out).output().unwrap(),
            _ => std::process::Command::new(exe()).arg("run").arg(&p).arg("--out").arg(&out).output().unwrap(),
        };
        let err = String::from_utf8_lossy(&cmd.stderr);
        if *how == "run" {
            assert!(!cmd.status.success() && err.contains("holds a finished run"), "{err}");
        }
        let m = manifest(&out);
        assert_eq!(m["status"], "interrupted", "{m}");
        let rows = m["streams"]["p1"]["frames"].as_u64().unwrap();
        assert!(rows > 0 && rows < 1_000_000);
        check_test_signal(&out.join("p1"), rows).unwrap();
    }
}

#[test]
fn a_line_that_is_not_utf8_is_counted_as_malformed_and_the_run_goes_on() {
    let tmp = tempfile::tempdir().unwrap();
    let port = free_port();
    let p = acquire_pipeline(tmp.path(), &format!("listen = \"127.0.0.1:{port}\""));
    let mut run = Run::start(&p, &tmp.path().join("run"), &[]);
    let mut lines: Vec<Vec<u8>> = (0..3000).map(signal_line).collect();
    lines.insert(1500, b"1500,\xff\xfe,garbage\n".to_vec());
    serve_lines(port, lines, 0.0).join().unwrap();
    assert_eq!(run.wait(LONG), Some(0), "{}", run.log());
    check_test_signal(&run.out.join("raw"), 3000).unwrap();
    let m = run.manifest();
    assert_eq!(counter(&m, "instrument", "not_utf8_lines"), 1);
    assert_eq!(counter(&m, "instrument", "malformed_lines"), 1);
}

/// `lines` served to an `acquire` run in `dir`: the finished run and the
/// acquire process's peak resident memory, bytes.
fn acquire_peak_rss(dir: &Path, lines: Vec<Vec<u8>>) -> (Run, u64) {
    let port = free_port();
    let p = acquire_pipeline(dir, &format!("listen = \"127.0.0.1:{port}\""));
    let mut run = Run::start(&p, &dir.join("run"), &[]);
    let writer = serve_lines(port, lines, 0.0);
    let mut peak = 0;
    while !writer.is_finished() {
        if let Some(pid) = run.pid("--stage", "instrument") {
            peak = peak.max(peak_rss(pid).unwrap_or(0));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    writer.join().unwrap();
    assert_eq!(run.wait(LONG), Some(0), "{}", run.log());
    (run, peak)
}

#[test]
fn an_endless_line_is_skipped_in_bounded_memory() {
    // The same stage reading only good lines: what the binary itself takes
    // (its size depends on the features it was built with).
    let plain = tempfile::tempdir().unwrap();
    let (_, base) = acquire_peak_rss(plain.path(), (0..1000).map(signal_line).collect());
    let tmp = tempfile::tempdir().unwrap();
    let junk = vec![b'7'; 64 << 20];
    let mut lines: Vec<Vec<u8>> = vec![junk, b"\n".to_vec()];
    lines.extend((0..1000).map(signal_line));
    let (run, peak) = acquire_peak_rss(tmp.path(), lines);
    let mb = |b: u64| b as f64 / 1e6;
    eprintln!("acquire peak RSS {:.1} MB, {:.1} MB with good lines only", mb(peak), mb(base));
    // Measured: no more than with good lines (10–16 MB either); buffering
    // the line would take 67 MB more.
    assert!(base > 0 && peak < base + 4_000_000, "acquire peak RSS {:.1} MB against {:.1} MB", mb(peak), mb(base));
    check_test_signal(&run.out.join("raw"), 1000).unwrap();
    assert_eq!(counter(&run.manifest(), "instrument", "overlong_lines"), 1);
    assert!(run.log().len() < 100_000, "the log holds no copy of the line");
}

#[test]
fn sigterm_ends_an_acquire_stage_waiting_for_its_instrument() {
    let tmp = tempfile::tempdir().unwrap();
    let p = acquire_pipeline(tmp.path(), &format!("listen = \"127.0.0.1:{}\"", free_port()));
    let mut run = Run::start(&p, &tmp.path().join("run"), &[]);
    std::thread::sleep(Duration::from_millis(1500));
    let t = Instant::now();
    signal(run.child.id(), libc::SIGTERM);
    assert_eq!(run.wait(LONG), Some(130), "{}", run.log());
    assert!(t.elapsed() < Duration::from_secs(5), "took {:?}", t.elapsed());
    assert_eq!(run.manifest()["status"], "interrupted");
}

#[test]
fn udp_at_full_speed_ends_and_counts_what_it_lost() {
    let tmp = tempfile::tempdir().unwrap();
    let port = std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let p = acquire_pipeline(tmp.path(), &format!("udp = \"127.0.0.1:{port}\", idle_timeout_s = 1"));
    // Made before the stage starts: on a loaded machine making them took
    // longer than the stage's idle timeout after the probe below.
    let n = 200_000u64;
    let lines: Vec<Vec<u8>> = (0..n).map(signal_line).collect();
    let mut run = Run::start(&p, &tmp.path().join("run"), &[]);
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    sock.connect(("127.0.0.1", port)).unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
    // Until the stage has bound its port, the kernel refuses datagrams.
    let deadline = Instant::now() + Duration::from_secs(20);
    while sock.send(b"").is_err()
        || sock.recv(&mut [0u8; 1]).is_err_and(|e| e.kind() == std::io::ErrorKind::ConnectionRefused)
    {
        assert!(Instant::now() < deadline, "the stage never bound its port");
    }
    // Unpaced; the last line alone and late, so the count can see the tail; no END.
    for chunk in lines[..n as usize - 1].chunks(20) {
        let _ = sock.send(&chunk.concat());
    }
    std::thread::sleep(Duration::from_millis(300));
    sock.send(&lines[n as usize - 1]).unwrap();
    let rc = run.wait(LONG);
    let m = run.manifest();
    let rows = m["streams"]["raw"]["frames"].as_u64().unwrap();
    let lost = counter(&m, "instrument", "instrument_missing");
    assert_eq!(rows + lost, n, "every frame is recorded or counted as lost: {m}");
    assert_eq!(rc, Some(if lost > 0 { 3 } else { 0 }), "{}", run.log());
    // The recording is contiguous whatever the network dropped.
    assert_eq!(m["streams"]["raw"]["gaps"], 0);
}

#[test]
fn an_instrument_counter_that_resets_keeps_the_stream_seq_monotonic() {
    let tmp = tempfile::tempdir().unwrap();
    let port = free_port();
    let p = acquire_pipeline(tmp.path(), &format!("listen = \"127.0.0.1:{port}\""));
    let mut run = Run::start(&p, &tmp.path().join("run"), &[]);
    let lines: Vec<Vec<u8>> = (0..2000).chain(0..2000).map(signal_line).collect();
    serve_lines(port, lines, 0.0).join().unwrap();
    assert_eq!(run.wait(LONG), Some(0), "{}", run.log());
    let m = run.manifest();
    assert_eq!(counter(&m, "instrument", "instrument_resets"), 1);
    // Stream seq 0..4000; frames 2000.. carry the restarted counter's values.
    check_stream(&run.out.join("raw"), 4000, |seq| magpipe_schemas::RawFrame {
        seq,
        ..magpipe_pipeline::kinds::test_signal::frame(seq % 2000)
    })
    .unwrap();
    assert_eq!(run.log().matches("went back").count(), 1, "one line, not one per frame");
}

#[test]
fn values_that_are_not_finite_become_flagged_missing_samples() {
    let tmp = tempfile::tempdir().unwrap();
    let port = free_port();
    let p = acquire_pipeline(tmp.path(), &format!("listen = \"127.0.0.1:{port}\""));
    let mut run = Run::start(&p, &tmp.path().join("run"), &[]);
    let mut lines: Vec<Vec<u8>> = (0..100).map(signal_line).collect();
    // Sensor 2's x axis (column 5) as `inf`, sensor 3's z (column 10) as 1e999.
    let edit = |line: &[u8], col: usize, v: &str| {
        let s = String::from_utf8(line.to_vec()).unwrap();
        let mut cells: Vec<String> = s.trim_end().split(',').map(String::from).collect();
        cells[col] = v.into();
        (cells.join(",") + "\n").into_bytes()
    };
    lines[10] = edit(&lines[10], 5, "inf");
    lines[20] = edit(&lines[20], 10, "1e999");
    serve_lines(port, lines, 0.0).join().unwrap();
    assert_eq!(run.wait(LONG), Some(0), "{}", run.log());
    assert_eq!(counter(&run.manifest(), "instrument", "nonfinite_values"), 2);
    let frames: Vec<magpipe_schemas::RawFrame> = magpipe_pipeline::recorder::existing_parts(&run.out.join("raw"))
        .iter()
        .flat_map(|p| magpipe_schemas::io::parquet::read_parquet(p).unwrap().0)
        .collect();
    assert_eq!(frames.len(), 100);
    use magpipe_schemas::frame::flags::dropout;
    assert!(frames[10].b_nt[1].iter().all(|v| v.is_nan()) && frames[10].flags & dropout(1) != 0);
    assert!(frames[20].b_nt[2].iter().all(|v| v.is_nan()) && frames[20].flags & dropout(2) != 0);
    assert!(frames.iter().all(|f| f.b_nt.iter().flatten().all(|v| !v.is_infinite())));
    assert!(frames[11].sensor_ok(1) && frames[21].sensor_ok(2));
}

fn refused(text: &str, want: &[&str]) {
    let tmp = tempfile::tempdir().unwrap();
    let p = pipeline(tmp.path(), "bad", text);
    let out = tmp.path().join("run");
    let r = std::process::Command::new(exe()).arg("run").arg(&p).arg("--out").arg(&out).output().unwrap();
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(!r.status.success(), "accepted: {text}");
    for w in want {
        assert!(err.contains(w), "`{w}` missing from: {err}");
    }
    assert!(!out.exists(), "nothing may start");
}

#[test]
fn part_seconds_out_of_range_is_refused_before_anything_starts() {
    refused(&chain(10, 1, &["p1"], "part_seconds = 1e300"), &["bad.toml:4:", "part_seconds", "0.1..=86400 s"]);
    refused(&chain(10, 1, &["p1"], "part_seconds = nan"), &["bad.toml:4:", "part_seconds"]);
}

#[test]
fn a_stream_recorded_twice_is_refused_before_anything_starts() {
    refused(&chain(10, 1, &["raw", "raw"], ""), &["bad.toml:3:", "`raw` is listed twice"]);
}

#[test]
fn a_truncated_or_foreign_parquet_to_replay_fails_once_without_restarts() {
    let tmp = tempfile::tempdir().unwrap();
    let good = tmp.path().join("good.parquet");
    let frames: Vec<_> = (0..5000).map(magpipe_pipeline::kinds::test_signal::frame).collect();
    magpipe_schemas::io::parquet::write_parquet(&good, &frames, &magpipe_schemas::FileMeta::new("t")).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let truncated = tmp.path().join("truncated.parquet");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let foreign = tmp.path().join("foreign.parquet");
    let truth: Vec<magpipe_schemas::TruthFrame> =
        (0..10).map(|seq| magpipe_schemas::TruthFrame { seq, ..Default::default() }).collect();
    magpipe_schemas::io::parquet::write_parquet(&foreign, &truth, &magpipe_schemas::FileMeta::new("t")).unwrap();
    for (file, says) in
        [(&truncated, "not a readable Parquet file"), (&foreign, "none of the field columns of a raw_frame file")]
    {
        let text = format!(
            "[pipeline]\nname = \"r\"\nrecord = [\"raw\"]\n\n[[stage]]\nname = \"source\"\nkind = \"replay\"\noutputs = [\"raw\"]\nparams = {{ file = \"{}\" }}\n",
            file.display()
        );
        let p = pipeline(tmp.path(), "replay", &text);
        let out = tmp.path().join(format!("run-{}", file.file_stem().unwrap().to_string_lossy()));
        let mut run = Run::start(&p, &out, &[]);
        assert_eq!(run.wait(LONG), Some(1));
        let log = run.log();
        assert_eq!(log.matches(says).count(), 1, "the error, once: {log}");
        assert!(log.contains(&file.display().to_string()) && !log.contains("restarting"), "{log}");
        assert_eq!(run.manifest()["status"], "failed");
    }
}

#[test]
fn replay_streams_a_large_file_in_bounded_memory() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("big.parquet");
    let n = 2_000_000u64;
    let mut w =
        magpipe_schemas::io::parquet::ParquetWriter::create(&file, &magpipe_schemas::FileMeta::new("t")).unwrap();
    for start in (0..n).step_by(65_536) {
        let chunk: Vec<_> = (start..(start + 65_536).min(n)).map(magpipe_pipeline::kinds::test_signal::frame).collect();
        w.write(&chunk).unwrap();
    }
    w.finish().unwrap();
    let text = format!(
        "[pipeline]\nname = \"r\"\nrecord = [\"raw\"]\n\n[[stage]]\nname = \"source\"\nkind = \"replay\"\noutputs = [\"raw\"]\nparams = {{ file = \"{}\" }}\n",
        file.display()
    );
    let p = pipeline(tmp.path(), "replay", &text);
    let mut run = Run::start(&p, &tmp.path().join("run"), &[]);
    let mut peak = 0;
    while run.child.try_wait().unwrap().is_none() {
        if let Some(pid) = run.pid("--stage", "source") {
            peak = peak.max(peak_rss(pid).unwrap_or(0));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    assert_eq!(run.wait(LONG), Some(0), "{}", run.log());
    // 2 M frames are 288 MB in memory; the replay holds a few record batches and its replay buffer.
    eprintln!("replay peak RSS {:.1} MB", peak as f64 / 1e6);
    assert!(peak > 0 && peak < 100 << 20, "replay peak RSS {} MB", peak >> 20);
    check_test_signal(&run.out.join("raw"), n).unwrap();
}
