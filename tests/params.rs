//! Every built-in kind's `params` are checked before any process starts: an
//! unknown key, a wrong type, a missing required parameter and a file that
//! does not exist are each refused with `FILE:LINE`, the stage, and the keys
//! the kind accepts.

mod support;

use std::path::Path;

use support::exe;

/// A source feeding the stage under test, for kinds that take an input.
const RAW: &str = "[[stage]]\nname = \"up\"\nkind = \"test-signal\"\noutputs = [\"raw\"]\nparams = { frames = 10 }\n\n";
const PRECALIBRATED: &str = "[[stage]]\nname = \"up\"\nkind = \"test-signal\"\noutputs = [\"raw\"]\nparams = { frames = 10 }\n\n[[stage]]\nname = \"p\"\nkind = \"precal\"\ninputs = [\"raw\"]\noutputs = [\"precalibrated\", \"solution\"]\nparams = { instrument = \"INSTRUMENT\" }\n\n";
const LOCATED: &str = "[[stage]]\nname = \"up\"\nkind = \"test-signal\"\noutputs = [\"raw\"]\nparams = { frames = 10 }\n\n[[stage]]\nname = \"p\"\nkind = \"precal\"\ninputs = [\"raw\"]\noutputs = [\"precalibrated\", \"solution\"]\nparams = { instrument = \"INSTRUMENT\" }\n\n[[stage]]\nname = \"b\"\nkind = \"base-locator\"\ninputs = [\"precalibrated\"]\noutputs = [\"stops\", \"base\"]\nparams = { instrument = \"INSTRUMENT\" }\n\n";
const CORRECTED: &str = "[[stage]]\nname = \"up\"\nkind = \"test-signal\"\noutputs = [\"raw\"]\nparams = { frames = 10 }\n\n[[stage]]\nname = \"c\"\nkind = \"correct\"\ninputs = [\"raw\"]\noutputs = [\"corrected\"]\nparams = { instrument = \"INSTRUMENT\", level = \"passport\" }\n\n";

struct Case {
    kind: &'static str,
    upstream: &'static str,
    inputs: &'static str,
    outputs: &'static str,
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
        good: "instrument = \"INSTRUMENT\"",
        keys: "instrument, reference",
        wrong_type: Some(("instrument = 3", "invalid type")),
        missing: Some(("reference = \"scalar\"", "instrument")),
        no_file: Some(("instrument = \"nope.toml\"", "instrument")),
    },
    Case {
        kind: "base-locator",
        upstream: PRECALIBRATED,
        inputs: "[\"precalibrated\"]",
        outputs: "[\"stops\", \"base\"]",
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
        good: "instrument = \"INSTRUMENT\", out = \"calibration.toml\"",
        keys: "instrument, out, variant",
        wrong_type: Some(("instrument = \"INSTRUMENT\", out = \"c.toml\", variant = 12", "invalid type")),
        missing: Some(("instrument = \"INSTRUMENT\"", "out")),
        no_file: Some(("instrument = \"nope.toml\", out = \"c.toml\"", "instrument")),
    },
];

fn repo(p: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p).display().to_string()
}

/// The pipeline text with the stage under test last, and the line of its `params`.
fn text(case: &Case, params: &str, replay: &Path) -> (String, usize) {
    let fill = |s: &str| {
        s.replace("SCENARIO", &repo("examples/scenarios/paper-bench.toml"))
            .replace("INSTRUMENT", &repo("examples/scenarios/paper-instrument.toml"))
            .replace("REPLAY", &replay.display().to_string())
    };
    let head = format!(
        "[pipeline]\nname = \"params\"\n\n{}[[stage]]\nname = \"under-test\"\nkind = \"{}\"\n{}outputs = {}\n",
        fill(case.upstream),
        case.kind,
        if case.inputs.is_empty() { String::new() } else { format!("inputs = {}\n", case.inputs) },
        case.outputs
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

fn refused(dir: &Path, case: &Case, what: &str, params: &str, replay: &Path, want: &[&str]) {
    let (t, line) = text(case, params, replay);
    let name = format!("{}-{what}", case.kind);
    let (err, started) = launch(dir, &name, &t).expect_err(&format!("{name} was accepted:\n{t}"));
    assert!(!started, "{name}: a refused pipeline started something: {err}");
    let at = format!("{name}.toml:{line}: stage `under-test`: params");
    assert!(err.contains(&at), "{name}: `{at}` missing from: {err}");
    let accepted = if case.keys.is_empty() {
        format!("kind `{}` takes no params", case.kind)
    } else {
        format!("kind `{}` accepts params {}", case.kind, case.keys)
    };
    assert!(err.contains(&accepted), "{name}: `{accepted}` missing from: {err}");
    for w in want {
        assert!(err.contains(w), "{name}: `{w}` missing from: {err}");
    }
}

#[test]
fn every_built_in_kind_refuses_bad_params_before_anything_starts_with_the_line_named() {
    let tmp = tempfile::tempdir().unwrap();
    let replay = tmp.path().join("ten.parquet");
    let frames: Vec<_> = (0..10).map(magpipe_pipeline::kinds::test_signal::frame).collect();
    magpipe_schemas::io::parquet::write_parquet(&replay, &frames, &magpipe_schemas::FileMeta::new("t")).unwrap();
    let mut checks = 0;
    for case in CASES {
        // The good params pass the check and run. No instrument listens for
        // `acquire`, and ten frames are no session to calibrate: those start
        // and then fail in a stage (the calibration's first, `precal`, fails
        // before the later ones have anything to fail on).
        let (t, _) = text(case, case.good, &replay);
        let fail_in_a_stage = ["acquire", "precal", "base-locator", "relative-pose"];
        match launch(tmp.path(), &format!("{}-good", case.kind), &t) {
            Ok(()) => assert!(!fail_in_a_stage.contains(&case.kind), "{}: ran without its input", case.kind),
            Err((e, started)) => assert!(
                fail_in_a_stage.contains(&case.kind) && started && !e.contains(": params") && e.contains("` failed"),
                "{}: good params refused: {e}",
                case.kind
            ),
        }
        let typo =
            if case.good.is_empty() { "treshold = 1".to_string() } else { format!("{}, treshold = 1", case.good) };
        refused(tmp.path(), case, "typo", &typo, &replay, &["unknown field `treshold`"]);
        checks += 1;
        if let Some((params, says)) = case.wrong_type {
            refused(tmp.path(), case, "type", params, &replay, &[says]);
            checks += 1;
        }
        if let Some((params, key)) = case.missing {
            refused(tmp.path(), case, "missing", params, &replay, &[key]);
            checks += 1;
        }
        if let Some((params, key)) = case.no_file {
            refused(tmp.path(), case, "nofile", params, &replay, &[&format!("{key}: `"), "does not exist"]);
            checks += 1;
        }
    }
    assert_eq!(checks, 10 + 9 + 8 + 7, "every case ran");
}

#[test]
fn values_out_of_range_are_refused_with_their_line() {
    let tmp = tempfile::tempdir().unwrap();
    let replay = tmp.path().join("none.parquet");
    std::fs::write(&replay, b"").unwrap();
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
        refused(tmp.path(), by_kind(kind), "range", params, &replay, &[says]);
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
