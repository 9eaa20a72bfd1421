//! Every built-in kind's `params` are checked before any process starts: an
//! unknown key, a wrong type, a missing required parameter and a file that
//! does not exist are each refused with `FILE:LINE`, the stage, and the keys
//! the kind accepts.

use std::path::Path;

use crate::support::exe;

/// A source feeding the stage under test, for kinds that take an input.
const RAW: &str = "[[stage]]\nname = \"up\"\nkind = \"test-signal\"\noutputs = [\"raw\"]\nparams = { frames = 10 }\n\n";
const PRECALIBRATED: &str = "[[stage]]\nname = \"up\"\nkind = \"test-signal\"\noutputs = [\"raw\"]\nparams = { frames = 10 }\n\n[[stage]]\nname = \"p\"\nkind = \"precal\"\ninputs = [\"raw\"]\noutputs = [\"precalibrated\", \"solution\"]\nparams = { instrument = \"INSTRUMENT\" }\n\n";
const LOCATED: &str = "[[stage]]\nname = \"up\"\nkind = \"test-signal\"\noutputs = [\"raw\"]\nparams = { frames = 10 }\n\n[[stage]]\nname = \"p\"\nkind = \"precal\"\ninputs = [\"raw\"]\noutputs = [\"precalibrated\", \"solution\"]\nparams = { instrument = \"INSTRUMENT\" }\n\n[[stage]]\nname = \"b\"\nkind = \"base-locator\"\ninputs = [\"precalibrated\"]\noutputs = [\"stops\", \"base\"]\nparams = { instrument = \"INSTRUMENT\" }\n\n";
const CORRECTED: &str = "[[stage]]\nname = \"up\"\nkind = \"test-signal\"\noutputs = [\"raw\"]\nparams = { frames = 10 }\n\n[[stage]]\nname = \"c\"\nkind = \"correct\"\ninputs = [\"raw\"]\noutputs = [\"corrected\"]\nparams = { instrument = \"INSTRUMENT\", level = \"passport\" }\n\n";
/// Corrected frames and the navigation over their time.
const CORRECTED_AND_NAV: &str = "[[stage]]\nname = \"up\"\nkind = \"test-signal\"\noutputs = [\"raw\"]\nparams = { frames = 10 }\n\n[[stage]]\nname = \"c\"\nkind = \"correct\"\ninputs = [\"raw\"]\noutputs = [\"corrected\"]\nparams = { instrument = \"INSTRUMENT\", level = \"passport\" }\n\n[[stage]]\nname = \"n\"\nkind = \"navigation\"\noutputs = [\"nav\"]\nparams = { file = \"NAV\" }\n\n";
const GEO: &str = "[[stage]]\nname = \"up\"\nkind = \"test-signal\"\noutputs = [\"raw\"]\nparams = { frames = 10 }\n\n[[stage]]\nname = \"c\"\nkind = \"correct\"\ninputs = [\"raw\"]\noutputs = [\"corrected\"]\nparams = { instrument = \"INSTRUMENT\", level = \"passport\" }\n\n[[stage]]\nname = \"n\"\nkind = \"navigation\"\noutputs = [\"nav\"]\nparams = { file = \"NAV\" }\n\n[[stage]]\nname = \"g\"\nkind = \"georeference\"\ninputs = [\"corrected\", \"nav\"]\noutputs = [\"geo\"]\nparams = { instrument = \"INSTRUMENT\" }\n\n";

struct Case {
    kind: &'static str,
    upstream: &'static str,
    inputs: &'static str,
    outputs: &'static str,
    /// More lines of the stage's entry (`input_type`, …).
    entry: &'static str,
    /// Whether the good params run here (the bridges need a second host:
    /// tests/integration/hosts.rs).
    runs_alone: bool,
    /// A valid `params` body.
    good: &'static str,
    keys: &'static str,
    wrong_type: Option<(&'static str, &'static str)>,
    /// `good` without a required parameter, and that parameter.
    missing: Option<(&'static str, &'static str)>,
    /// `good` with a file that does not exist, and its key.
    no_file: Option<(&'static str, &'static str)>,
}

const CASES: &[Case] = &[
    Case {
        kind: "simulate",
        upstream: "",
        inputs: "",
        outputs: "[\"raw\"]",
        entry: "",
        runs_alone: true,
        good: "scenario = \"SCENARIO\"",
        keys: "scenario, seed, phases",
        wrong_type: Some(("scenario = \"SCENARIO\", seed = \"one\"", "invalid type")),
        missing: Some(("seed = 3", "scenario")),
        no_file: Some(("scenario = \"nope.toml\"", "scenario")),
    },
    Case {
        kind: "test-signal",
        upstream: "",
        inputs: "",
        outputs: "[\"raw\"]",
        entry: "",
        runs_alone: true,
        good: "frames = 10",
        keys: "frames, rate_hz",
        wrong_type: Some(("frames = \"ten\"", "invalid type")),
        missing: Some(("rate_hz = 10", "frames")),
        no_file: None,
    },
    Case {
        kind: "replay",
        upstream: "",
        inputs: "",
        outputs: "[\"raw\"]",
        entry: "",
        runs_alone: true,
        good: "file = \"REPLAY\"",
        keys: "file, rate, speed",
        wrong_type: Some(("file = \"REPLAY\", speed = \"fast\"", "invalid type")),
        missing: Some(("rate = \"full\"", "file")),
        no_file: Some(("file = \"nope.parquet\"", "file")),
    },
    Case {
        kind: "acquire",
        upstream: "",
        inputs: "",
        outputs: "[\"raw\"]",
        entry: "",
        runs_alone: true,
        good: "connect = \"127.0.0.1:1\"",
        keys: "listen, connect, udp, device, max_line_bytes, idle_timeout_s",
        wrong_type: Some(("listen = \"127.0.0.1:1\", max_line_bytes = \"big\"", "invalid type")),
        missing: Some(("max_line_bytes = 1024", "listen, connect, udp or device")),
        no_file: Some(("device = \"/nonexistent/ttyUSB9\"", "device")),
    },
    Case {
        kind: "passthrough",
        upstream: RAW,
        inputs: "[\"raw\"]",
        outputs: "[\"out\"]",
        entry: "",
        runs_alone: true,
        good: "",
        keys: "",
        wrong_type: None,
        missing: None,
        no_file: None,
    },
    Case {
        kind: "correct",
        upstream: RAW,
        inputs: "[\"raw\"]",
        outputs: "[\"out\"]",
        entry: "",
        runs_alone: true,
        good: "instrument = \"INSTRUMENT\", level = \"passport\"",
        keys: "instrument, calibration, level",
        wrong_type: Some(("instrument = \"INSTRUMENT\", level = 3", "wanted string or table")),
        missing: Some(("level = \"full\", instrument = \"INSTRUMENT\"", "calibration")),
        no_file: Some(("instrument = \"INSTRUMENT\", calibration = \"nope.toml\"", "calibration")),
    },
    Case {
        kind: "locate",
        upstream: CORRECTED,
        inputs: "[\"corrected\"]",
        outputs: "[\"out\"]",
        entry: "",
        runs_alone: true,
        good: "threshold_nt_per_m = 5",
        keys: "threshold_nt_per_m",
        wrong_type: Some(("threshold_nt_per_m = \"high\"", "invalid type")),
        missing: None,
        no_file: None,
    },
    Case {
        kind: "precal",
        upstream: RAW,
        inputs: "[\"raw\"]",
        outputs: "[\"precalibrated\", \"solution\"]",
        entry: "",
        runs_alone: true,
        good: "instrument = \"INSTRUMENT\"",
        keys: "instrument, reference, sensors",
        wrong_type: Some(("instrument = 3", "invalid type")),
        missing: Some(("reference = \"scalar\"", "instrument")),
        no_file: Some(("instrument = \"nope.toml\"", "instrument")),
    },
    Case {
        kind: "base-locator",
        upstream: PRECALIBRATED,
        inputs: "[\"precalibrated\"]",
        outputs: "[\"stops\", \"base\"]",
        entry: "",
        runs_alone: true,
        good: "instrument = \"INSTRUMENT\"",
        keys: "instrument",
        wrong_type: Some(("instrument = [1]", "invalid type")),
        missing: Some(("", "instrument")),
        no_file: Some(("instrument = \"nope.toml\"", "instrument")),
    },
    Case {
        kind: "relative-pose",
        upstream: LOCATED,
        inputs: "[\"precalibrated\", \"solution\", \"stops\", \"base\"]",
        outputs: "[\"pose\"]",
        entry: "",
        runs_alone: true,
        good: "instrument = \"INSTRUMENT\", out = \"calibration.toml\"",
        keys: "instrument, out, variant, reference",
        wrong_type: Some(("instrument = \"INSTRUMENT\", out = \"c.toml\", variant = 12", "invalid type")),
        missing: Some(("instrument = \"INSTRUMENT\"", "out")),
        no_file: Some(("instrument = \"nope.toml\", out = \"c.toml\"", "instrument")),
    },
    Case {
        kind: "acquire-nav",
        upstream: "",
        inputs: "",
        outputs: "[\"nav\"]",
        entry: "",
        runs_alone: true,
        good: "connect = \"127.0.0.1:1\"",
        keys: "listen, connect, udp, device, max_line_bytes, idle_timeout_s",
        wrong_type: Some(("udp = 7", "invalid type")),
        missing: Some(("idle_timeout_s = 3", "listen, connect, udp or device")),
        no_file: Some(("device = \"/nonexistent/ttyACM9\"", "device")),
    },
    Case {
        kind: "navigation",
        upstream: "",
        inputs: "",
        outputs: "[\"nav\"]",
        entry: "",
        runs_alone: true,
        good: "file = \"NAV\"",
        keys: "file",
        wrong_type: Some(("file = 2", "invalid type")),
        missing: Some(("", "file")),
        no_file: Some(("file = \"nope.csv\"", "file")),
    },
    Case {
        kind: "georeference",
        upstream: CORRECTED_AND_NAV,
        inputs: "[\"corrected\", \"nav\"]",
        outputs: "[\"geo\"]",
        entry: "",
        runs_alone: true,
        good: "instrument = \"INSTRUMENT\", date = \"2026-06-01\"",
        keys: "instrument, origin_deg, date, line_baseline_m, min_line_m",
        wrong_type: Some(("instrument = \"INSTRUMENT\", origin_deg = 52", "invalid type")),
        missing: Some(("date = \"2026-06-01\"", "instrument")),
        no_file: Some(("instrument = \"nope.toml\"", "instrument")),
    },
    Case {
        kind: "targets",
        upstream: GEO,
        inputs: "[\"geo\"]",
        outputs: "[\"targets\"]",
        entry: "",
        runs_alone: true,
        good: "instrument = \"INSTRUMENT\", misfit_limit = 0.3",
        keys: "instrument, calibration, threshold_nt_per_m, misfit_limit, geojson",
        wrong_type: Some(("instrument = \"INSTRUMENT\", geojson = true", "invalid type")),
        missing: Some(("misfit_limit = 0.3", "instrument")),
        no_file: Some(("instrument = \"nope.toml\"", "instrument")),
    },
    Case {
        kind: "grid",
        upstream: GEO,
        inputs: "[\"geo\"]",
        outputs: "[]",
        entry: "",
        runs_alone: true,
        good: "cell_m = 0.5",
        keys: "cell_m, out",
        wrong_type: Some(("cell_m = \"half\"", "invalid type")),
        missing: None,
        no_file: None,
    },
];

/// The bridges between hosts, built with feature `zenoh`.
const ZENOH_CASES: &[Case] = &[
    Case {
        kind: "zenoh-publish",
        upstream: RAW,
        inputs: "[\"raw\"]",
        outputs: "[]",
        entry: "input_type = \"raw_frame\"\n",
        runs_alone: false,
        good: "key = \"k\", endpoint = \"tcp/127.0.0.1:1\", subscribers = [\"ground\"]",
        keys: "key, mode, endpoint, subscribers, replay_frames, when_full, linger_s",
        wrong_type: Some(("key = \"k\", endpoint = \"tcp/127.0.0.1:1\", subscribers = \"ground\"", "invalid type")),
        missing: Some(("key = \"k\", subscribers = [\"ground\"]", "endpoint")),
        no_file: None,
    },
    Case {
        kind: "zenoh-subscribe",
        upstream: "",
        inputs: "",
        outputs: "[\"raw\"]",
        entry: "output_type = \"raw_frame\"\n",
        runs_alone: false,
        good: "key = \"k\", endpoint = \"tcp/127.0.0.1:1\", host = \"ground\"",
        keys: "key, mode, endpoint, host",
        wrong_type: Some(("key = \"k\", endpoint = \"tcp/127.0.0.1:1\", host = 3", "invalid type")),
        missing: Some(("key = \"k\", endpoint = \"tcp/127.0.0.1:1\"", "host")),
        no_file: None,
    },
];

/// Every kind's case: the registry's kinds that this build has.
fn cases() -> Vec<&'static Case> {
    let bridges = if cfg!(feature = "zenoh") { ZENOH_CASES } else { &[] };
    CASES.iter().chain(bridges).collect()
}

fn repo(p: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p).display().to_string()
}

/// The pipeline text with the stage under test last, and the line of its `params`.
fn text(case: &Case, params: &str, files: &Files) -> (String, usize) {
    let fill = |s: &str| {
        s.replace("SCENARIO", &repo("examples/scenarios/paper-bench.toml"))
            .replace("INSTRUMENT", &repo("examples/scenarios/paper-instrument.toml"))
            .replace("REPLAY", &files.replay.display().to_string())
            .replace("NAV", &files.nav.display().to_string())
    };
    let head = format!(
        "[pipeline]\nname = \"params\"\n\n{}[[stage]]\nname = \"under-test\"\nkind = \"{}\"\n{}outputs = {}\n{}",
        fill(case.upstream),
        case.kind,
        if case.inputs.is_empty() { String::new() } else { format!("inputs = {}\n", case.inputs) },
        case.outputs,
        case.entry,
    );
    let line = head.matches('\n').count() + 1;
    (format!("{head}params = {{ {} }}\n", fill(params)), line)
}

/// Runs `magpipe run` on `text`: `Ok(())` if it ran to a complete end, else
/// its stderr and whether the run started at all.
fn launch(dir: &Path, name: &str, text: &str) -> Result<(), (String, bool)> {
    let p = dir.join(format!("{name}.toml"));
    std::fs::write(&p, text).unwrap();
    let out = dir.join(format!("run-{name}"));
    let r = std::process::Command::new(exe())
        .arg("run")
        .arg(&p)
        .arg("--out")
        .arg(&out)
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap();
    if r.status.success() {
        return Ok(());
    }
    Err((String::from_utf8_lossy(&r.stderr).to_string(), out.exists()))
}

fn refused(dir: &Path, case: &Case, what: &str, params: &str, files: &Files, want: &[&str]) {
    let (t, line) = text(case, params, files);
    let name = format!("{}-{what}", case.kind);
    let (err, started) = launch(dir, &name, &t).expect_err(&format!("{name} was accepted:\n{t}"));
    assert!(!started, "{name}: a refused pipeline started something: {err}");
    let at = format!("{name}.toml:{line}: stage `under-test`: params");
    assert!(err.contains(&at), "{name}: `{at}` missing from: {err}");
    let accepted = if case.keys.is_empty() {
        format!("kind `{}` takes no params", case.kind)
    } else {
        format!("kind `{}` accepts params {} (", case.kind, case.keys)
    };
    assert!(err.contains(&accepted), "{name}: `{accepted}` missing from: {err}");
    for w in want {
        assert!(err.contains(w), "{name}: `{w}` missing from: {err}");
    }
}

/// The files the cases' params name: ten raw frames to replay, and a
/// navigation track over the test signal's first ten frames.
struct Files {
    replay: std::path::PathBuf,
    nav: std::path::PathBuf,
}

impl Files {
    fn new(dir: &Path) -> Self {
        let replay = dir.join("ten.parquet");
        let frames: Vec<_> = (0..10).map(magpipe_pipeline::kinds::test_signal::frame).collect();
        let meta = magpipe_schemas::FileMeta::new("t");
        magpipe_schemas::io::parquet::write_parquet(&replay, &frames, &meta).unwrap();
        let nav = dir.join("nav.parquet");
        let rows: Vec<_> = (0..10)
            .map(|i| magpipe_schemas::NavFrame {
                seq: i,
                t_s: frames[i as usize].t_s,
                geodetic: [52.0, 13.0 + 1e-6 * i as f64, 100.0],
                enu_m: [f64::NAN; 3],
                attitude_deg: [0.0; 3],
                quaternion: [1.0, 0.0, 0.0, 0.0],
                velocity_ned_m_s: [0.0, 0.03, 0.0],
            })
            .collect();
        magpipe_schemas::io::parquet::write_parquet(&nav, &rows, &meta).unwrap();
        Self { replay, nav }
    }
}

#[test]
fn every_built_in_kind_refuses_bad_params_before_anything_starts_with_the_line_named() {
    let cases = cases();
    for kind in magpipe::kinds::KINDS.kinds() {
        assert!(cases.iter().any(|c| c.kind == kind.name()), "kind `{}` has no case here", kind.name());
    }
    assert_eq!(cases.len(), magpipe::kinds::KINDS.kinds().len(), "a case for a kind the registry lacks");
    let tmp = tempfile::tempdir().unwrap();
    let files = Files::new(tmp.path());
    let mut checks = 0;
    for case in &cases {
        // The good params pass the check and run. No instrument listens for
        // `acquire`, and ten frames are no session to calibrate: those start
        // and then fail in a stage (the calibration's first, `precal`, fails
        // before the later ones have anything to fail on).
        let (t, _) = text(case, case.good, &files);
        // Nor are they a survey to map (`grid`: no anomaly without a date).
        let fail_in_a_stage = ["acquire", "acquire-nav", "precal", "base-locator", "relative-pose", "grid"];
        if case.runs_alone {
            match launch(tmp.path(), &format!("{}-good", case.kind), &t) {
                Ok(()) => assert!(!fail_in_a_stage.contains(&case.kind), "{}: ran without its input", case.kind),
                Err((e, started)) => assert!(
                    fail_in_a_stage.contains(&case.kind)
                        && started
                        && !e.contains(": params")
                        && e.contains("` failed"),
                    "{}: good params refused: {e}",
                    case.kind
                ),
            }
        }
        let typo =
            if case.good.is_empty() { "treshold = 1".to_string() } else { format!("{}, treshold = 1", case.good) };
        refused(tmp.path(), case, "typo", &typo, &files, &["unknown field `treshold`"]);
        checks += 1;
        if let Some((params, says)) = case.wrong_type {
            refused(tmp.path(), case, "type", params, &files, &[says]);
            checks += 1;
        }
        if let Some((params, key)) = case.missing {
            refused(tmp.path(), case, "missing", params, &files, &[key]);
            checks += 1;
        }
        if let Some((params, key)) = case.no_file {
            refused(tmp.path(), case, "nofile", params, &files, &[&format!("{key}: `"), "does not exist"]);
            checks += 1;
        }
    }
    let bridges = if cfg!(feature = "zenoh") { 2 + 2 + 2 } else { 0 };
    assert_eq!(checks, 15 + 14 + 12 + 11 + bridges, "every case ran");
}

#[test]
fn values_out_of_range_are_refused_with_their_line() {
    let tmp = tempfile::tempdir().unwrap();
    let files = Files::new(tmp.path());
    let by_kind = |k: &str| CASES.iter().find(|c| c.kind == k).unwrap();
    let cases = [
        ("test-signal", "frames = 10, rate_hz = inf", "rate_hz = inf must be in 0.001..=10000000 Hz"),
        ("replay", "file = \"REPLAY\", rate = \"recorded\", speed = -3", "speed = -3 must be in"),
        ("replay", "file = \"REPLAY\", rate = \"fast\"", "unknown variant `fast`, expected `full` or `recorded`"),
        ("locate", "threshold_nt_per_m = 0", "threshold_nt_per_m = 0 must be in"),
        (
            "relative-pose",
            "instrument = \"INSTRUMENT\", out = \"c.toml\", variant = \"7\"",
            "use \"3\", \"6\", \"9\", \"12\" or \"6+sweep\"",
        ),
        ("precal", "instrument = \"INSTRUMENT\", reference = -5", "give \"scalar\" or a field magnitude in nT"),
        ("acquire", "udp = \"127.0.0.1:1\", idle_timeout_s = 0", "idle_timeout_s = 0 must be in 0.1..=86400 s"),
        ("simulate", "scenario = \"SCENARIO\", phases = [\"precal\", \"sruvey\"]", "unknown variant `sruvey`"),
    ];
    for (kind, params, says) in cases {
        refused(tmp.path(), by_kind(kind), "range", params, &files, &[says]);
    }
}

#[test]
fn a_custom_stage_of_an_unknown_frame_type_is_refused_with_its_line() {
    let tmp = tempfile::tempdir().unwrap();
    let text = format!(
        "[pipeline]\nname = \"c\"\n\n{RAW}[[stage]]\nname = \"mine\"\nkind = \"custom\"\ncommand = \"true\"\ninputs = [\"raw\"]\ninput_type = \"corrected_frames\"\noutputs = [\"o\"]\n"
    );
    let (err, started) = launch(tmp.path(), "custom", &text).unwrap_err();
    assert!(!started, "{err}");
    assert!(err.contains("custom.toml:15:") && err.contains("unknown frame type `corrected_frames`"), "{err}");
    assert!(err.contains("raw_frame, corrected_frame, target_frame, truth_frame"), "{err}");
}
