//! Helpers shared by the integration tests: pipelines written on the
//! fly, runs started in the background, processes found and killed, and
//! recorded streams checked frame by frame against the test signal.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use magpipe_pipeline::recorder::existing_parts;
use magpipe_schemas::io::parquet::read_parquet;
use magpipe_schemas::{RawFrame, Record};

pub fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

pub fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_magpipe")
}

/// Simulates the default bench session into `dir/session`.
pub fn simulate_session(dir: &Path) -> PathBuf {
    simulate_scenario(dir, "paper-bench")
}

/// `magpipe simulate examples/scenarios/SCENARIO.toml` into `dir/SCENARIO`.
pub fn simulate_scenario(dir: &Path, scenario: &str) -> PathBuf {
    let session = dir.join(scenario);
    let sim = Command::new(exe())
        .args(["simulate", &repo(&format!("examples/scenarios/{scenario}.toml")).display().to_string(), "--out"])
        .arg(&session)
        .output()
        .unwrap();
    assert!(sim.status.success(), "{}", String::from_utf8_lossy(&sim.stderr));
    session
}

/// The streams of the calibration chain, in order.
pub const CHAIN_STREAMS: [&str; 6] = ["raw", "precalibrated", "precal", "stops", "base", "pose"];

/// `replay` of `session/raw.parquet` (at `speed`× its recorded rate, or as
/// fast as it goes) → `precal` → `base-locator` → `relative-pose` →
/// `calibration.toml`, recording `record`; `extra` goes into `[pipeline]`.
/// `between` is a stage reading `precalibrated` whose output `filtered` the
/// base locator reads instead.
pub fn calibration_chain(
    session: &Path,
    speed: Option<f64>,
    record: &[&str],
    extra: &str,
    between: Option<&str>,
) -> String {
    let record: Vec<String> = record.iter().map(|r| format!("\"{r}\"")).collect();
    let rate = match speed {
        Some(s) => format!("rate = \"recorded\", speed = {s}"),
        None => "rate = \"full\"".into(),
    };
    let instrument = repo("examples/scenarios/paper-instrument.toml").display().to_string();
    let mut t = format!(
        "[pipeline]\nname = \"bench\"\nrecord = [{}]\n{extra}\n\n[[stage]]\nname = \"source\"\nkind = \"replay\"\noutputs = [\"raw\"]\nparams = {{ file = \"{}\", {rate} }}\n\n[[stage]]\nname = \"precal\"\nkind = \"precal\"\ninputs = [\"raw\"]\noutputs = [\"precalibrated\", \"precal\"]\nparams = {{ instrument = \"{instrument}\" }}\n\n",
        record.join(", "),
        session.join("raw.parquet").display()
    );
    let located = match between {
        Some(stage) => {
            t.push_str(stage);
            t.push_str("\n\n");
            "filtered"
        }
        None => "precalibrated",
    };
    t.push_str(&format!(
        "[[stage]]\nname = \"base-locator\"\nkind = \"base-locator\"\ninputs = [\"{located}\"]\noutputs = [\"stops\", \"base\"]\nparams = {{ instrument = \"{instrument}\" }}\n\n[[stage]]\nname = \"relative-pose\"\nkind = \"relative-pose\"\ninputs = [\"precalibrated\", \"precal\", \"stops\", \"base\"]\noutputs = [\"pose\"]\nparams = {{ instrument = \"{instrument}\", out = \"calibration.toml\" }}\n"
    ));
    t
}

/// Calibration values without what differs between two runs (time, id).
pub fn calibration_values(path: &Path) -> toml::Table {
    let mut t: toml::Table = toml::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    t.remove("id");
    t.remove("provenance");
    t
}

/// The calibration of the whole `session` by `magpipe calibrate` (the
/// library, no engine), as [`calibration_values`].
pub fn library_calibration(session: &Path, instrument: &Path) -> toml::Table {
    let out = session.with_file_name("library-calibration.toml");
    let cal = Command::new(exe())
        .arg("calibrate")
        .arg(session)
        .arg("--instrument")
        .arg(instrument)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(cal.status.success(), "{}", String::from_utf8_lossy(&cal.stderr));
    calibration_values(&out)
}

/// Writes `text` as `dir/NAME.toml`.
pub fn pipeline(dir: &Path, name: &str, text: &str) -> PathBuf {
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

/// `test-signal` of `frames` frames → `stages` pass-through stages (p1, p2,
/// …), streams `raw` and each stage's output; `extra` goes into `[pipeline]`.
pub fn chain(frames: u64, stages: usize, record: &[&str], extra: &str) -> String {
    let record: Vec<String> = record.iter().map(|r| format!("\"{r}\"")).collect();
    let mut t = format!(
        "[pipeline]\nname = \"chain\"\nrecord = [{}]\n{extra}\n\n[[stage]]\nname = \"source\"\nkind = \"test-signal\"\noutputs = [\"raw\"]\nparams = {{ frames = {frames} }}\nrestart = {{ on_failure = {{ max_restarts = 1000 }} }}\n",
        record.join(", ")
    );
    for k in 1..=stages {
        let input = if k == 1 { "raw".to_string() } else { format!("p{}", k - 1) };
        t += &format!(
            "\n[[stage]]\nname = \"p{k}\"\nkind = \"passthrough\"\ninputs = [\"{input}\"]\noutputs = [\"p{k}\"]\nrestart = {{ on_failure = {{ max_restarts = 1000 }} }}\n"
        );
    }
    t
}

/// A `magpipe run` in the background, its log in `out.log` beside `out`.
pub struct Run {
    pub child: Child,
    pub out: PathBuf,
    pub pipeline: PathBuf,
    log: PathBuf,
}

impl Run {
    pub fn start(pipeline: &Path, out: &Path, extra: &[&str]) -> Self {
        Self::start_with_env(pipeline, out, extra, &[])
    }

    /// [`Run::start`] with `env` set for the launcher and its stages.
    pub fn start_with_env(pipeline: &Path, out: &Path, extra: &[&str], env: &[(&str, &str)]) -> Self {
        let log = out.with_extension("log");
        let child = Command::new(exe())
            .arg("run")
            .arg(pipeline)
            .arg("--out")
            .arg(out)
            .args(extra)
            .envs(env.iter().copied())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap();
        Self { child, out: out.into(), pipeline: pipeline.into(), log }
    }

    /// Waits at most `limit`; returns the exit code (None: killed by a signal).
    pub fn wait(&mut self, limit: Duration) -> Option<i32> {
        let deadline = Instant::now() + limit;
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                return s.code();
            }
            if Instant::now() > deadline {
                let _ = self.child.kill();
                panic!("the run did not end within {limit:?}:\n{}", self.log());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    pub fn manifest(&self) -> serde_json::Value {
        manifest(&self.out)
    }

    /// The pid of the process started with `flag NAME` (`--stage p2`, `--record p3`).
    pub fn pid(&self, flag: &str, name: &str) -> Option<i32> {
        process_pid(&self.pipeline, flag, name)
    }
}

/// The run's manifest as JSON; every one the tests look at also reads back
/// as the typed manifest that `inspect` and the report read, saying the same.
pub fn manifest(run: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(run.join("manifest.json"))
        .unwrap_or_else(|e| panic!("{}: no manifest: {e}", run.display()));
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let typed = magpipe_pipeline::manifest::Manifest::read(run).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(typed.status.to_string(), v["status"].as_str().unwrap_or_default());
    assert_eq!(serde_json::to_value(&typed.problems).unwrap(), v["problems"]);
    assert_eq!(typed.streams.len(), v["streams"].as_object().map_or(0, |s| s.len()));
    v
}

pub fn process_pid(pipeline: &Path, flag: &str, name: &str) -> Option<i32> {
    let want = [flag, name, "--pipeline", &pipeline.display().to_string()].join("\0");
    std::fs::read_dir("/proc").ok()?.flatten().find_map(|e| {
        let pid: i32 = e.file_name().to_str()?.parse().ok()?;
        let cmd = std::fs::read(e.path().join("cmdline")).ok()?;
        String::from_utf8_lossy(&cmd).contains(&want).then_some(pid)
    })
}

pub fn kill9(pid: i32) {
    // SAFETY: kill(2) on a process of this test's run.
    unsafe { libc::kill(pid, libc::SIGKILL) };
}

pub fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(pid as libc::pid_t, sig) };
}

/// Peak resident memory of a process so far, bytes (`VmHWM`).
pub fn peak_rss(pid: i32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    Some(line.split_whitespace().nth(1)?.parse::<u64>().ok()? * 1024)
}

/// Rows recorded in a stream directory so far (complete parts only).
pub fn recorded_rows(dir: &Path) -> u64 {
    existing_parts(dir).iter().filter_map(|p| magpipe_schemas::io::parquet::row_count(p).ok()).sum()
}

pub fn wait_for_rows(dir: &Path, rows: u64, limit: Duration) {
    let deadline = Instant::now() + limit;
    while recorded_rows(dir) < rows {
        assert!(Instant::now() < deadline, "{}: fewer than {rows} rows after {limit:?}", dir.display());
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Whether two frames are the same bit for bit (NaN included).
pub fn same_bits<R: Record>(a: &R, b: &R) -> bool {
    (0..R::columns().len()).all(|c| match (a.get(c), b.get(c)) {
        (magpipe_schemas::columns::Value::F64(x), magpipe_schemas::columns::Value::F64(y)) => {
            x.to_bits() == y.to_bits()
        }
        (x, y) => x == y,
    })
}

/// Checks that the recorded stream in `dir` is exactly frames `0..n` with
/// `expect(seq)` as content; reads one part at a time. Returns `n`.
pub fn check_stream<R: Record>(dir: &Path, n: u64, expect: impl Fn(u64) -> R) -> Result<u64, String> {
    let mut next = 0u64;
    for part in existing_parts(dir) {
        let (frames, _) = read_parquet::<R>(&part).map_err(|e| e.to_string())?;
        for f in frames {
            if f.seq() != next {
                return Err(format!("{}: seq {} where {next} was due", part.display(), f.seq()));
            }
            if !same_bits(&f, &expect(next)) {
                return Err(format!("{}: frame {next} differs from what was sent", part.display()));
            }
            next += 1;
        }
    }
    if next != n {
        return Err(format!("{}: {next} frames recorded, {n} sent", dir.display()));
    }
    Ok(n)
}

pub fn check_test_signal(dir: &Path, n: u64) -> Result<u64, String> {
    check_stream::<RawFrame>(dir, n, magpipe_pipeline::kinds::test_signal::frame)
}

/// The binary of example stage `name` (`tests/stages/`). `cargo test` builds
/// a package's examples with its tests, with the same features and profile,
/// so the binary beside the test is the one of this build; a second `cargo
/// build` here would build the engine again with other features (it took 3 min 46 s of CI).
pub fn example_stage(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let path = exe.parent().and_then(Path::parent).unwrap().join("examples").join(name);
    assert!(
        path.is_file(),
        "{} not built: run the tests with `cargo test` (it builds the examples), or `cargo build --examples` first",
        path.display()
    );
    path
}

/// `examples/pipelines/survey.toml` written into `dir` with its calibration
/// replaced by `calibration` and its scenario paths made absolute.
pub fn survey_pipeline(dir: &Path, calibration: &Path) -> PathBuf {
    let text = std::fs::read_to_string(repo("examples/pipelines/survey.toml"))
        .unwrap()
        .replace("../../out/bench/calibration.toml", calibration.to_str().unwrap())
        .replace("../scenarios/", repo("examples/scenarios/").to_str().unwrap());
    let path = dir.join("survey.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// The `correct` stage of a survey pipeline: the grid's instrument,
/// calibration `cal`, raw in, corrected out.
pub fn correct_stage(cal: &Path) -> String {
    format!(
        r#"
[[stage]]
name = "correct"
kind = "correct"
inputs = ["raw"]
outputs = ["corrected"]
params = {{ calibration = "{cal}", instrument = "{instrument}" }}
"#,
        cal = cal.display(),
        instrument = repo("examples/scenarios/survey-grid-instrument.toml").display(),
    )
}

/// [`correct_stage`] and a `georeference` stage after it (corrected and
/// nav in, geo out) around the grid's origin, with `extra` params.
pub fn correct_and_georeference(cal: &Path, extra: &str) -> String {
    format!(
        r#"{correct}
[[stage]]
name = "georeference"
kind = "georeference"
inputs = ["corrected", "nav"]
outputs = ["geo"]
params = {{ instrument = "{instrument}", origin_deg = [55.75, 37.62, 150.0]{extra} }}
"#,
        correct = correct_stage(cal),
        instrument = repo("examples/scenarios/survey-grid-instrument.toml").display(),
    )
}

/// The twin's grid survey (`examples/scenarios/survey-grid.toml`) with its
/// lines `line_length_m` long, the survey alone, written as
/// `DIR/NAME.toml`; with the twin and its true calibration (`DIR/truth.toml`).
pub fn long_grid_survey(dir: &Path, name: &str, line_length_m: f64) -> (PathBuf, magpipe_twin::Twin, PathBuf) {
    let scenario = dir.join(format!("{name}.toml"));
    std::fs::write(
        &scenario,
        format!(
            "base = \"{}\"\ninstrument = \"{}\"\n\n[survey]\nline_length_m = {line_length_m:?}\n",
            repo("examples/scenarios/survey-grid.toml").display(),
            repo("examples/scenarios/survey-grid-instrument.toml").display()
        ),
    )
    .unwrap();
    let mut l = magpipe_twin::Scenario::load(&scenario).unwrap();
    l.scenario.precal = None;
    l.scenario.bench = None;
    let twin = magpipe_twin::Twin::new(l).unwrap();
    let cal = dir.join("truth.toml");
    twin.truth_calibration().save(&cal).unwrap();
    (scenario, twin, cal)
}
