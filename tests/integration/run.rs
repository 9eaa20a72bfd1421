//! `magpipe run` end to end: stages as processes over shared memory.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use crate::support::example_stage;
use crate::support::repo;
use magpipe_pipeline::recorder::existing_parts;
use magpipe_schemas::io::parquet::read_parquet;
use magpipe_schemas::{RawFrame, TruthFrame};
use magpipe_twin::{Scenario, Twin};

fn magpipe_run(pipeline: &Path, out: &Path) -> Output {
    Command::new(crate::support::exe()).arg("run").arg(pipeline).arg("--out").arg(out).output().expect("magpipe starts")
}

fn recorded(dir: &Path) -> Vec<RawFrame> {
    existing_parts(dir).iter().flat_map(|p| read_parquet::<RawFrame>(p).expect("parts are readable").0).collect()
}

/// What the source emits, generated here in-process from the same scenario.
fn source_frames() -> Vec<RawFrame> {
    let twin = Twin::new(Scenario::load(&repo("examples/scenarios/paper-bench.toml")).unwrap()).unwrap();
    let mut all = Vec::new();
    twin.generate(10_000, |r: &[RawFrame], _: &[TruthFrame]| -> Result<(), ()> {
        all.extend_from_slice(r);
        Ok(())
    })
    .unwrap();
    all
}

fn assert_ok(out: &Output) {
    assert!(
        out.status.success(),
        "magpipe run failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn passthrough_records_exactly_what_the_source_emitted_and_runs_are_isolated() {
    let tmp = tempfile::tempdir().unwrap();
    let pipeline = repo("examples/pipelines/passthrough.toml");
    // Two runs at once: their shared-memory services carry different run ids.
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    let other = std::thread::spawn({
        let (pipeline, b) = (pipeline.clone(), b.clone());
        move || magpipe_run(&pipeline, &b)
    });
    let out = magpipe_run(&pipeline, &a);
    assert_ok(&out);
    assert_ok(&other.join().unwrap());
    let want = format!("{:?}", source_frames());
    for run in [&a, &b] {
        for stream in ["raw", "p3"] {
            let got = recorded(&run.join(stream));
            assert_eq!(got.len(), 66_000, "{stream}");
            assert!(format!("{got:?}") == want, "{}: {stream} differs from the source", run.display());
        }
        let manifest: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("manifest.json")).unwrap()).unwrap();
        assert_eq!(manifest["streams"]["p3"]["frames"], 66_000);
        assert_eq!(manifest["processes"].as_array().unwrap().len(), 6, "4 stages + 2 recorders");
        assert!(manifest["processes"].as_array().unwrap().iter().all(|p| p["exit"] == "exit status 0"));
    }
}

#[test]
fn a_bad_pipeline_is_refused_before_anything_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(repo("examples/pipelines/passthrough.toml")).unwrap();
    let bad = repo("examples/pipelines").join(format!(".bad-{}.toml", std::process::id()));
    std::fs::write(&bad, text.replacen("kind = \"passthrough\"", "kind = \"passthru\"", 1)).unwrap();
    let out_dir = tmp.path().join("never");
    let out = magpipe_run(&bad, &out_dir);
    std::fs::remove_file(&bad).unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    let line = text.lines().position(|l| l == "kind = \"passthrough\"").unwrap() + 1;
    assert!(err.contains(&format!(".toml:{line}:")) && err.contains("unknown kind `passthru`"), "{err}");
    assert!(!out_dir.exists(), "nothing may start for a bad pipeline");
}

#[test]
fn an_unusable_output_directory_is_refused_before_anything_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("a-file");
    std::fs::write(&file, "x").unwrap();
    let out = magpipe_run(&repo("examples/pipelines/passthrough.toml"), &file.join("run"));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("run directory") && err.contains("a-file") && err.contains("--out"), "{err}");
    assert!(!err.contains("started"), "no stage may start: {err}");
}

/// Runs the passthrough example once, then writes into `tmp` a copy whose
/// source replays that recording with `params` (e.g. `file = …, rate = …`,
/// `{file}` standing for the recorded stream) and `extra` header lines.
/// Returns the new pipeline file and the first run's directory.
fn replaying_pipeline(tmp: &Path, params: &str, extra: &str) -> (PathBuf, PathBuf) {
    let first = tmp.join("first");
    assert_ok(&magpipe_run(&repo("examples/pipelines/passthrough.toml"), &first));
    let params = params.replace("{file}", &first.join("raw").display().to_string());
    let text = std::fs::read_to_string(repo("examples/pipelines/passthrough.toml"))
        .unwrap()
        .replace(
            "kind = \"simulate\"\noutputs = [\"raw\"]\nparams = { scenario = \"../scenarios/paper-bench.toml\" }",
            &format!("kind = \"replay\"\noutputs = [\"raw\"]\nparams = {{ {params} }}"),
        )
        .replace("record = [\"raw\", \"p3\"]", &format!("record = [\"raw\", \"p3\"]\n{extra}"));
    assert!(text.contains("kind = \"replay\""), "the example's source stanza changed");
    let pipeline = tmp.join("replay.toml");
    std::fs::write(&pipeline, text).unwrap();
    (pipeline, first)
}

#[test]
fn a_recording_replays_into_a_new_run_with_the_same_result() {
    let tmp = tempfile::tempdir().unwrap();
    let (pipeline, first) = replaying_pipeline(tmp.path(), "file = \"{file}\"", "");
    let second = tmp.path().join("second");
    assert_ok(&magpipe_run(&pipeline, &second));
    let (a, b) = (recorded(&first.join("p3")), recorded(&second.join("p3")));
    assert_eq!(a.len(), 66_000);
    assert_eq!(b.len(), a.len());
    for (x, y) in a.iter().zip(&b) {
        assert!(format!("{x:?}") == format!("{y:?}"), "the replayed run differs:\n{x:?}\n{y:?}");
    }
}

#[test]
fn sigint_stops_the_run_cleanly_with_every_recording_readable() {
    let tmp = tempfile::tempdir().unwrap();
    // Replay at the recorded rate: 66 000 frames at 100 Hz would take 11 minutes.
    let (pipeline, _) = replaying_pipeline(tmp.path(), "file = \"{file}\", rate = \"recorded\"", "");
    let out = tmp.path().join("paced");
    let mut child =
        Command::new(crate::support::exe()).arg("run").arg(&pipeline).arg("--out").arg(&out).spawn().unwrap();
    std::thread::sleep(std::time::Duration::from_millis(2500));
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
    let started = std::time::Instant::now();
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(130), "an interrupted run says so: {status:?}");
    assert!(started.elapsed() < std::time::Duration::from_secs(10), "shutdown took {:?}", started.elapsed());
    let (raw, p3) = (recorded(&out.join("raw")), recorded(&out.join("p3")));
    assert!(!raw.is_empty() && raw.len() < 66_000, "{} frames", raw.len());
    assert_eq!(raw.len(), p3.len(), "what the source sent, every stage delivered");
    assert!(p3.iter().enumerate().all(|(i, f)| f.seq == i as u64));
    let manifest = crate::support::manifest(&out);
    assert_eq!(manifest["status"], "interrupted");
    assert_eq!(manifest["streams"]["p3"]["frames"], p3.len());
    // inspect reads it back and lists its problems.
    let inspected = Command::new(crate::support::exe()).arg("inspect").arg(&out).output().unwrap();
    let text = String::from_utf8_lossy(&inspected.stdout);
    assert!(text.contains("of pipeline `passthrough`, interrupted ("), "{text}");
    assert!(text.contains("  problem: the run was interrupted (SIGINT/SIGTERM)"), "{text}");
}

/// The pid of the process started with `flag NAME` (`--stage p2`,
/// `--record p3`) in the run of `pipeline`.
fn process_pid(pipeline: &Path, flag: &str, name: &str) -> Option<i32> {
    let want = [flag, name, "--pipeline", &pipeline.display().to_string()].join("\0");
    std::fs::read_dir("/proc").ok()?.flatten().find_map(|e| {
        let pid: i32 = e.file_name().to_str()?.parse().ok()?;
        let cmd = std::fs::read(e.path().join("cmdline")).ok()?;
        String::from_utf8_lossy(&cmd).contains(&want).then_some(pid)
    })
}

#[test]
fn a_killed_middle_stage_is_restarted_and_nothing_is_lost_or_duplicated() {
    kill_and_check("--stage", "p2");
}

#[test]
fn a_killed_recorder_is_restarted_and_its_recording_is_complete() {
    kill_and_check("--record", "p3");
}

/// Runs the passthrough chain paced at 100× the recorded rate, with parts of
/// 5000 rows, kills one process with SIGKILL mid-run, stops the run with
/// SIGINT, and checks that p3's recording holds exactly the frames raw's does.
fn kill_and_check(flag: &str, victim: &str) {
    let tmp = tempfile::tempdir().unwrap();
    let (pipeline, _) =
        replaying_pipeline(tmp.path(), "file = \"{file}\", rate = \"recorded\", speed = 100.0", "part_rows = 5000");
    let out = tmp.path().join("paced");
    let mut run = Command::new(crate::support::exe())
        .arg("run")
        .arg(&pipeline)
        .arg("--out")
        .arg(&out)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(2000));
    let pid = process_pid(&pipeline, flag, victim).expect("the victim is running");
    // SAFETY: kill(2) on a process of this test's run.
    unsafe { libc::kill(pid, libc::SIGKILL) };
    std::thread::sleep(std::time::Duration::from_millis(4000));
    let again = process_pid(&pipeline, flag, victim).expect("the victim was restarted");
    assert_ne!(again, pid);
    unsafe { libc::kill(run.id() as libc::pid_t, libc::SIGINT) };
    let stderr = {
        use std::io::Read;
        let mut s = String::new();
        run.stderr.take().unwrap().read_to_string(&mut s).unwrap();
        s
    };
    let status = run.wait().unwrap();
    assert_eq!(status.code(), Some(130), "stopped by SIGINT: {stderr}");
    assert!(stderr.contains("killed by signal 9") || stderr.contains("signal 9"), "the crash is reported: {stderr}");
    let (raw, p3) = (recorded(&out.join("raw")), recorded(&out.join("p3")));
    // At 100× the recorded 100 Hz, frames were in flight when p2 died.
    assert!(raw.len() > 20_000, "{}", raw.len());
    assert!(stderr.contains("replayed"), "the upstream stage replayed to the restarted {victim}: {stderr}");
    assert!(existing_parts(&out.join("p3")).len() > 3, "several parts");
    assert_eq!(p3.len(), raw.len(), "downstream of the killed stage: lost or duplicated frames\n{stderr}");
    assert!(p3.iter().enumerate().all(|(i, f)| f.seq == i as u64), "p3 is not 0..n in order");
}

#[test]
fn shared_memory_left_by_a_killed_run_is_removed_by_the_next() {
    // A pid that is surely gone: a child that has exited.
    let mut gone = Command::new("true").spawn().unwrap();
    let dead = gone.id();
    gone.wait().unwrap();
    let stale_shm = PathBuf::from(format!("/dev/shm/mp_{dead:x}pdead_test.segment"));
    let stale_dir = PathBuf::from(format!("/tmp/iceoryx2/nodes/{dead}"));
    std::fs::create_dir_all(&stale_dir).unwrap();
    let stale_node = stale_dir.join(format!("mp_{dead:x}pdead_node.details"));
    std::fs::write(&stale_shm, b"x").unwrap();
    std::fs::write(&stale_node, b"x").unwrap();
    let tmp = tempfile::tempdir().unwrap();
    assert_ok(&magpipe_run(&repo("examples/pipelines/passthrough.toml"), &tmp.path().join("r")));
    assert!(!stale_shm.exists() && !stale_node.exists(), "stale files survived");
    // And a finished run leaves none of its own.
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tmp.path().join("r/manifest.json")).unwrap()).unwrap();
    let run = manifest["run_id"].as_str().unwrap().to_string();
    let leftovers: Vec<_> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&format!("mp_{run}_")))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

fn panic_stage() -> PathBuf {
    example_stage("panic-on-seq")
}

/// test-signal → correct (passport) → a custom stage on corrected frames.
fn corrected_custom_pipeline(tmp: &Path, n: u64, input_type: &str) -> PathBuf {
    let text = format!(
        "[pipeline]\nname = \"custom-corrected\"\nrecord = [\"corrected\", \"copied\"]\n\n[[stage]]\nname = \"source\"\nkind = \"test-signal\"\noutputs = [\"raw\"]\nparams = {{ frames = {n} }}\n\n[[stage]]\nname = \"correct\"\nkind = \"correct\"\ninputs = [\"raw\"]\noutputs = [\"corrected\"]\nparams = {{ instrument = \"{}\", level = \"passport\" }}\n\n[[stage]]\nname = \"mine\"\nkind = \"custom\"\ncommand = \"{}\"\ninputs = [\"{}\"]\ninput_type = \"{input_type}\"\noutput_type = \"corrected_frame\"\noutputs = [\"copied\"]\nrestart = \"never\"\n",
        repo("examples/scenarios/paper-instrument.toml").display(),
        example_stage("copy-corrected").display(),
        if input_type == "corrected_frame" { "corrected" } else { "raw" },
    );
    let path = tmp.join("custom-corrected.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn a_custom_stage_on_corrected_frames_runs_in_and_out() {
    let tmp = tempfile::tempdir().unwrap();
    let n = 50_000;
    let p = corrected_custom_pipeline(tmp.path(), n, "corrected_frame");
    let out = tmp.path().join("run");
    let r = magpipe_run(&p, &out);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    // Both streams hold what the passport correction makes of each frame.
    let inst =
        magpipe_schemas::instrument::Instrument::load(&repo("examples/scenarios/paper-instrument.toml")).unwrap();
    let correction = magpipe_correction::Correction::passport(&inst).unwrap();
    let expect = |seq| {
        let mut f = [magpipe_schemas::CorrectedFrame::default()];
        correction.apply_slice(&[magpipe_pipeline::kinds::test_signal::frame(seq)], &mut f);
        f[0]
    };
    for stream in ["corrected", "copied"] {
        let mut next = 0;
        for part in existing_parts(&out.join(stream)) {
            for f in read_parquet::<magpipe_schemas::CorrectedFrame>(&part).unwrap().0 {
                // Debug prints every f64 exactly (NaN as NaN): the same bits.
                assert_eq!(format!("{f:?}"), format!("{:?}", expect(next)), "{stream} frame {next}");
                next += 1;
            }
        }
        assert_eq!(next, n, "{stream}");
    }
}

#[test]
fn a_custom_program_whose_frames_differ_from_its_entry_stops_naming_both_types() {
    let tmp = tempfile::tempdir().unwrap();
    // The entry says raw frames in; the program reads corrected frames.
    let p = corrected_custom_pipeline(tmp.path(), 1000, "raw_frame");
    let r = magpipe_run(&p, &tmp.path().join("run"));
    let err = String::from_utf8_lossy(&r.stderr);
    assert_eq!(r.status.code(), Some(1), "{err}");
    assert!(err.contains("stream `raw` carries raw_frame frames, this program handles corrected_frame"), "{err}");
}

fn panicking_pipeline(tmp: &Path, policy: &str) -> PathBuf {
    let text = format!(
        "[pipeline]\nname = \"panic\"\nrecord = [\"out\"]\n\n[[stage]]\nname = \"source\"\nkind = \"simulate\"\noutputs = [\"raw\"]\nparams = {{ scenario = \"{}\" }}\n\n[[stage]]\nname = \"fragile\"\nkind = \"custom\"\ncommand = \"{}\"\ninputs = [\"raw\"]\noutputs = [\"out\"]\non_panic = \"{policy}\"\nparams = {{ panic_on = 1234 }}\n",
        repo("examples/scenarios/paper-bench.toml").display(),
        panic_stage().display()
    );
    let path = tmp.join(format!("panic-{policy}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn a_stage_that_panics_on_a_frame_stops_the_run_naming_the_seq() {
    let tmp = tempfile::tempdir().unwrap();
    let out = magpipe_run(&panicking_pipeline(tmp.path(), "stop"), &tmp.path().join("r"));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("panicked on the frame with seq 1234"), "{err}");
    assert!(err.contains("stage `fragile` failed (exit status 70)"), "{err}");
    assert!(!err.contains("restarting"), "a deterministic panic must not be restarted: {err}");
}

#[test]
fn a_stage_that_panics_on_a_frame_skips_exactly_that_frame_under_skip() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("r");
    let out = magpipe_run(&panicking_pipeline(tmp.path(), "skip"), &run);
    assert_ok(&out);
    let seqs: Vec<u64> = recorded(&run.join("out")).iter().map(|f| f.seq).collect();
    assert_eq!(seqs, (0..66_000).filter(|&s| s != 1234).collect::<Vec<_>>());
}

#[test]
fn when_the_launcher_is_killed_its_stages_drain_and_the_recordings_are_complete() {
    let tmp = tempfile::tempdir().unwrap();
    let (pipeline, _) = replaying_pipeline(tmp.path(), "file = \"{file}\", rate = \"recorded\", speed = 100.0", "");
    let out = tmp.path().join("orphaned");
    let mut run = Command::new(crate::support::exe()).arg("run").arg(&pipeline).arg("--out").arg(&out).spawn().unwrap();
    std::thread::sleep(std::time::Duration::from_millis(1500));
    run.kill().unwrap(); // SIGKILL: no chance to stop anything itself
    run.wait().unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    while ["--stage", "--record"]
        .iter()
        .any(|f| ["source", "p1", "p2", "p3", "raw"].iter().any(|n| process_pid(&pipeline, f, n).is_some()))
    {
        assert!(std::time::Instant::now() < deadline, "stages of a dead launcher are still running");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let (raw, p3) = (recorded(&out.join("raw")), recorded(&out.join("p3")));
    assert!(!raw.is_empty() && raw.len() < 66_000, "{}", raw.len());
    assert_eq!(p3.len(), raw.len());
    assert!(p3.iter().enumerate().all(|(i, f)| f.seq == i as u64));
}

/// A CSV from another tool without the `flags` column: `replay` takes the
/// columns `magpipe precal` and `convert` take, defaulted the same way.
#[test]
fn replay_takes_a_csv_without_the_optional_columns() {
    use magpipe_schemas::Record;
    use magpipe_schemas::columns::{Value, phase_name};
    let tmp = tempfile::tempdir().unwrap();
    let columns: Vec<usize> =
        (0..RawFrame::columns().len()).filter(|&c| RawFrame::columns()[c].name != "flags").collect();
    let mut text = columns.iter().map(|&c| RawFrame::columns()[c].name.as_str()).collect::<Vec<_>>().join(",");
    for seq in 0..500 {
        let f = magpipe_pipeline::kinds::test_signal::frame(seq);
        let cells: Vec<String> = columns
            .iter()
            .map(|&c| match f.get(c) {
                Value::F64(x) if x.is_nan() => String::new(),
                Value::F64(x) => format!("{x:?}"),
                Value::U64(v) => v.to_string(),
                Value::U32(v) => v.to_string(),
                Value::Phase(p) => phase_name(p).to_string(),
                Value::Name(n) => n.to_string(),
            })
            .collect();
        text += &format!("\n{}", cells.join(","));
    }
    let csv = tmp.path().join("other-tool.csv");
    std::fs::write(&csv, text + "\n").unwrap();
    let p = crate::support::pipeline(
        tmp.path(),
        "replay-csv",
        &format!(
            "[pipeline]\nname = \"replay-csv\"\nrecord = [\"raw\"]\n\n[[stage]]\nname = \"replay\"\nkind = \"replay\"\noutputs = [\"raw\"]\nparams = {{ file = \"{}\" }}\n",
            csv.display()
        ),
    );
    let out = magpipe_run(&p, &tmp.path().join("run"));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    crate::support::check_test_signal(&tmp.path().join("run/raw"), 500).unwrap();
}
