//! Survey correction through the process pipeline:
//! `cargo bench --bench survey_pipeline`. A 2·10⁶-frame survey is simulated
//! and calibrated, then replayed at full speed through `correct` and
//! `locate`, each its own process over shared memory (only the targets are
//! recorded). Reports frames per second of the whole run, process start-up
//! included, and of each stage from its own log (frames over its elapsed time).

use std::path::Path;
use std::process::Command;
use std::time::Instant;

const LINES: usize = 100;
const FRAMES: usize = 2_000_000;

fn main() {
    let exe = env!("CARGO_BIN_EXE_magpipe");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let tmp = tempfile::tempdir().expect("temp dir");
    let line_length_m = FRAMES as f64 / LINES as f64 / 100.0;
    let scenario = std::fs::read_to_string(root.join("examples/scenarios/paper-bench.toml"))
        .expect("scenario")
        .replace("lines = 5", &format!("lines = {LINES}"))
        .replace("line_length_m = 20.0", &format!("line_length_m = {line_length_m}"))
        .replace(
            "instrument = \"paper-instrument.toml\"",
            &format!("instrument = \"{}\"", root.join("examples/scenarios/paper-instrument.toml").display()),
        );
    let scenario_path = tmp.path().join("long-survey.toml");
    std::fs::write(&scenario_path, scenario).expect("write scenario");
    let session = tmp.path().join("session");
    let ok = |c: &mut Command| {
        let out = c.output().expect("magpipe runs");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    ok(Command::new(exe).arg("simulate").arg(&scenario_path).arg("--out").arg(&session));
    let cal = tmp.path().join("calibration.toml");
    ok(Command::new(exe).arg("calibrate").arg(&session).arg("--out").arg(&cal));
    let pipeline = format!(
        "[pipeline]\nname = \"survey-speed\"\nrecord = [\"targets\"]\n\n[[stage]]\nname = \"replay\"\nkind = \"replay\"\noutputs = [\"raw\"]\nparams = {{ file = \"{}\" }}\n\n[[stage]]\nname = \"correct\"\nkind = \"correct\"\ninputs = [\"raw\"]\noutputs = [\"corrected\"]\nparams = {{ calibration = \"{}\", instrument = \"{}\" }}\n\n[[stage]]\nname = \"locate\"\nkind = \"locate\"\ninputs = [\"corrected\"]\noutputs = [\"targets\"]\n",
        session.join("raw.parquet").display(),
        cal.display(),
        session.join("instrument.toml").display()
    );
    let pipeline_path = tmp.path().join("survey-speed.toml");
    std::fs::write(&pipeline_path, pipeline).expect("write pipeline");
    let frames = magpipe_schemas::io::parquet::row_count(&session.join("raw.parquet")).expect("rows");
    let t0 = Instant::now();
    let out = Command::new(exe)
        .arg("run")
        .arg(&pipeline_path)
        .arg("--out")
        .arg(tmp.path().join("run"))
        .env("RUST_LOG", "info")
        .output()
        .expect("run");
    let secs = t0.elapsed().as_secs_f64();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // The logs' colour codes off: ESC [ … m.
    let mut log = String::new();
    let mut in_escape = false;
    for ch in String::from_utf8_lossy(&out.stderr).chars() {
        match (in_escape, ch) {
            (false, '\u{1b}') => in_escape = true,
            (true, 'm') => in_escape = false,
            (true, _) => {}
            (false, c) => log.push(c),
        }
    }
    println!(
        "{frames} frames replay → correct → locate, 3 processes + 1 recorder: {:.2} s wall, {:.2} M frames/s (start-up and the replay's Parquet read included)",
        secs,
        frames as f64 / secs / 1e6
    );
    // Each stage's own rate: frames in over the time from its first to its
    // last frame ("stage done" log lines).
    for line in log.lines().filter(|l| l.contains("stage done")) {
        let field = |key: &str| {
            line.split_whitespace()
                .find_map(|w| w.strip_prefix(&format!("{key}=")))
                .map(|v| v.trim_matches('"').to_string())
        };
        if let (Some(stage), Some(n), Some(t)) = (field("stage"), field("frames_in"), field("elapsed_s"))
            && let (Ok(n), Ok(t)) = (n.parse::<f64>(), t.parse::<f64>())
            && n > 0.0
        {
            println!("  stage {stage:<18} {n:.0} frames in {t:.2} s: {:.2} M frames/s", n / t / 1e6);
        }
    }
}
