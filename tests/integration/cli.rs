//! The `magpipe` binary end to end: help texts, simulate → files that other
//! tools read, convert, inspect.

use crate::support;
use std::path::Path;
use std::process::Command;

use crate::support::{repo, survey_pipeline};
use magpipe_schemas::calibration::{Calibration, CalibrationKind};
use magpipe_schemas::io::{csv, parquet};
use magpipe_schemas::{RawFrame, TruthFrame};

fn magpipe() -> Command {
    Command::new(support::exe())
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("magpipe runs");
    assert!(
        out.status.success(),
        "{:?} failed:\n{}\n{}",
        cmd,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn every_command_has_help_with_an_example() {
    let top = run_ok(magpipe().arg("--help"));
    // Every command the help lists, so a new one cannot be left out here.
    let listed: Vec<&str> = top
        .split("Commands:\n")
        .nth(1)
        .unwrap_or_else(|| panic!("no command list: {top}"))
        .lines()
        .take_while(|l| !l.trim().is_empty())
        .filter_map(|l| l.split_whitespace().next())
        .filter(|c| *c != "help")
        .collect();
    let mut known = vec![
        "simulate",
        "inspect",
        "convert",
        "precal",
        "calibrate",
        "compare",
        "run",
        "recover",
        "kinds",
        "reprocess",
        "report",
        "grid",
        "export",
    ];
    if cfg!(feature = "zenoh") {
        known.push("zenoh-router");
    }
    for sub in &known {
        assert!(listed.contains(sub), "{sub} is not in the help's list: {top}");
    }
    for sub in listed {
        let help = run_ok(magpipe().args([sub, "--help"]));
        assert!(help.contains("Example: magpipe"), "{sub}: {help}");
    }
}

#[test]
fn kinds_lists_every_kind_with_its_ports_and_params() {
    let out = run_ok(magpipe().arg("kinds"));
    // Every kind of the registry the binary runs, none left out, each
    // parameter with its doc comment.
    for kind in magpipe::kinds::KINDS.kinds() {
        let entry = out
            .split("\n\n")
            .find(|e| e.starts_with(&format!("{}\n", kind.name())))
            .unwrap_or_else(|| panic!("{}: {out}", kind.name()));
        for p in kind.param_docs() {
            assert!(
                entry.contains(&format!("`{}`", p.key)) && entry.contains(&p.doc),
                "{}: {}: {entry}",
                kind.name(),
                p.key
            );
        }
    }
    for (kind, ports, params) in [
        ("simulate", "in: (a source)\n  out: `raw_frame`, `nav_frame`", "params:\n    `scenario`: "),
        ("test-signal", "out: `raw_frame`", "`frames`: Frames in the stream."),
        ("replay", "out: `raw_frame`", "`rate` (optional; one of `full`, `recorded`): "),
        ("acquire", "out: `raw_frame`", "`idle_timeout_s` (optional): "),
        ("passthrough", "in: `in` (`raw_frame`)\n  out: `raw_frame`", "params: none"),
        (
            "correct",
            "in: `raw` (`raw_frame`)\n  out: `corrected_frame`",
            "`level` (optional; one of `full`, `precal`, `passport`)",
        ),
        ("locate", "in: `corrected` (`corrected_frame`)\n  out: `target_frame`", "`threshold_nt_per_m` (optional)"),
        ("precal", "in: `raw` (`raw_frame`)\n  out: `precalibrated_frame`, `precal_solution`", "`sensors` (optional)"),
        (
            "base-locator",
            "in: `precalibrated` (`precalibrated_frame`)\n  out: `bench_stop`, `base_solution`",
            "`instrument`: ",
        ),
        (
            "relative-pose",
            "in: `precalibrated` (`precalibrated_frame`), `precal` (`precal_solution`), `stops` (`bench_stop`), `base` (`base_solution`)\n  out: `pose_solution` (each optional)",
            "`out`: ",
        ),
        (
            "georeference",
            "in: `corrected` (`corrected_frame`), `nav` (`nav_frame`)\n  out: `geo_frame`",
            "`origin_deg` (optional)",
        ),
    ] {
        let entry =
            out.split("\n\n").find(|e| e.starts_with(&format!("{kind}\n"))).unwrap_or_else(|| panic!("{kind}: {out}"));
        assert!(entry.contains(ports) && entry.contains(params), "{kind}: {entry}");
    }
    assert!(out.contains("\ncustom\n"), "{out}");
    if cfg!(feature = "zenoh") {
        for (kind, ports) in [
            ("zenoh-publish", "in: `in` (any: `input_type`)\n  out: (a sink)"),
            ("zenoh-subscribe", "in: (a source)\n  out: any: `output_type`"),
        ] {
            let entry = out.split("\n\n").find(|e| e.starts_with(&format!("{kind}\n")));
            assert!(entry.is_some_and(|e| e.contains(ports)), "{kind}: {out}");
        }
    }
    // The table the README carries comes from the same place.
    assert_eq!(run_ok(magpipe().args(["kinds", "--markdown"])), magpipe::kinds::markdown_table());
}

fn simulate(dir: &Path) -> String {
    run_ok(
        magpipe().arg("simulate").arg(repo("examples/scenarios/paper-bench.toml")).arg("--out").arg(dir).arg("--csv"),
    )
}

#[test]
fn simulate_writes_a_self_contained_session() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("bench");
    let stdout = simulate(&dir);
    assert!(stdout.contains("precal") && stdout.contains("bench") && stdout.contains("survey"), "{stdout}");
    let (raw, meta) = parquet::read_parquet::<RawFrame>(&dir.join("raw.parquet")).unwrap();
    let (truth, _) = parquet::read_parquet::<TruthFrame>(&dir.join("truth_frames.parquet")).unwrap();
    assert_eq!(raw.len(), truth.len());
    assert!(raw.iter().zip(&truth).all(|(r, t)| r.seq == t.seq));
    assert_eq!(meta.instrument_id, "tmg-paper");
    assert!(meta.extra.contains_key("scenario_sha256"));
    let csv_frames: Vec<RawFrame> = csv::read_csv(&dir.join("raw.csv")).unwrap();
    assert_eq!(format!("{csv_frames:?}"), format!("{raw:?}"), "CSV and Parquet hold the same frames");
    let cal = Calibration::load(&dir.join("truth.toml")).unwrap();
    assert_eq!(cal.kind, CalibrationKind::Truth);
    assert_eq!(cal.sensors.len(), 4);

    // The copied scenario points at the copied instrument: the session re-simulates identically.
    let again = tmp.path().join("again");
    run_ok(magpipe().arg("simulate").arg(dir.join("scenario.toml")).arg("--out").arg(&again));
    let (raw2, _) = parquet::read_parquet::<RawFrame>(&again.join("raw.parquet")).unwrap();
    assert_eq!(format!("{raw2:?}"), format!("{raw:?}"));
}

/// pyarrow and DuckDB read the files as they are (`.ci/run` installs both).
#[test]
fn pyarrow_and_duckdb_read_the_recording() {
    let probe = Command::new("python3").args(["-c", "import pyarrow, duckdb"]).status();
    assert!(
        probe.is_ok_and(|s| s.success()),
        "this test needs python3 with pyarrow and duckdb: pip install pyarrow duckdb (as .ci/run does)"
    );
    let tmp = tempfile::tempdir().unwrap();
    simulate(tmp.path());
    let script = r#"
import sys, pyarrow.parquet as pq, duckdb
d = sys.argv[1]
t = pq.read_table(f"{d}/raw.parquet")
assert t.schema.field("s1_x_nt").metadata[b"unit"] == b"nT"
assert t.schema.metadata[b"magpipe.instrument_id"] == b"tmg-paper"
n = duckdb.sql(f"select count(*) from '{d}/raw.parquet' where phase = 'bench'").fetchall()[0][0]
m = duckdb.sql(f"select count(*) from '{d}/truth_frames.parquet'").fetchall()[0][0]
print(t.num_rows, n, m)
"#;
    let out = run_ok(Command::new("python3").args(["-c", script]).arg(tmp.path()));
    assert_eq!(out.trim(), "66000 26000 66000", "{out}");
}

#[test]
fn convert_round_trips_and_inspect_reports_gaps() {
    let tmp = tempfile::tempdir().unwrap();
    let frames: Vec<RawFrame> = [0u64, 1, 2, 5, 5, 6]
        .iter()
        .map(|&seq| RawFrame { seq, t_s: seq as f64 * 0.01, ..Default::default() })
        .collect();
    let src = tmp.path().join("in.csv");
    csv::write_csv(&src, &frames).unwrap();
    let pq_path = tmp.path().join("x.parquet");
    run_ok(magpipe().arg("convert").arg(&src).arg(&pq_path));
    let (back, _) = parquet::read_parquet::<RawFrame>(&pq_path).unwrap();
    assert_eq!(format!("{back:?}"), format!("{frames:?}"));
    let report = run_ok(magpipe().arg("inspect").arg(&pq_path));
    assert!(report.contains("1 gaps (2 frames missing), 1 duplicates"), "{report}");
}

#[test]
fn bad_input_fails_with_the_file_named() {
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("bad.csv");
    std::fs::write(&bad, "seq,t_s\n1,0.0\n").unwrap();
    // Even with backtraces asked for, a user's mistake is one paragraph,
    // without colour codes in a pipe.
    let out = magpipe().arg("inspect").arg(&bad).env("RUST_BACKTRACE", "1").output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.csv") && err.contains("s1_x_nt"), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(!err.contains("backtrace") && !err.contains('\x1b'), "{err}");
}

#[test]
fn calibrate_then_compare_with_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    simulate(dir.path());
    let cal = dir.path().join("calibration.toml");
    let out = run_ok(magpipe().arg("calibrate").arg(dir.path()).arg("--out").arg(&cal));
    assert!(out.contains("closing check: PASSED") && out.contains("Table 3"), "{out}");
    let c = Calibration::load(&cal).expect("a valid calibration file");
    assert_eq!(c.kind, CalibrationKind::Estimate);
    assert!(c.id.starts_with("cal-") && c.closing_check.as_ref().is_some_and(|k| k.passed));
    // Every non-base sensor has the applied pose and the other variants.
    for s in c.sensors.iter().filter(|s| s.id != c.base_sensor) {
        assert_eq!(s.pose.as_ref().unwrap().variant, "6+sweep");
        let variants: Vec<&str> = s.pose_variants.iter().map(|p| p.variant.as_str()).collect();
        assert_eq!(variants, ["3", "6", "9", "12", "sweep"]);
    }
    let table = run_ok(magpipe().arg("compare").arg(&cal).arg(dir.path().join("truth.toml")));
    let last = table.lines().last().unwrap();
    let worst: f64 = last.rsplit(' ').next().unwrap().parse().unwrap();
    assert!(last.contains("parameters: RMS err/σ") && worst < 5.0, "{table}");
    // A bad variant name is refused before any work.
    let bad = magpipe().arg("calibrate").arg(dir.path()).args(["--variant", "7", "--out"]).arg(&cal).output().unwrap();
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("--variant `7`"));
}

/// The warnings of a misfitting variant name the cause: variant 3 fits no
/// displacement, and each sensor's warning gives the displacement variant 6
/// finds, which is the twin's true one.
#[test]
fn a_pose_variant_that_misfits_warns_with_the_cause_the_data_point_to() {
    let dir = tempfile::tempdir().unwrap();
    simulate(dir.path());
    let cal = dir.path().join("calibration.toml");
    let out = magpipe().arg("calibrate").arg(dir.path()).args(["--variant", "3", "--out"]).arg(&cal).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    let truth = Calibration::load(&dir.path().join("truth.toml")).unwrap();
    let mut named = 0;
    for s in truth.sensors.iter().filter(|s| s.id != truth.base_sensor) {
        let p = &s.pose.as_ref().unwrap().params;
        let d = ["displacement_x_m", "displacement_y_m", "displacement_z_m"].map(|n| p[n].value);
        let true_mm = d.iter().map(|v| v * v).sum::<f64>().sqrt() * 1e3;
        let line = err.lines().find(|l| l.contains("WARN") && l.contains(&format!("sensor=\"{}\"", s.id)));
        let line = line.unwrap_or_else(|| panic!("no warning for {}: {err}", s.id));
        assert!(line.contains("fits no displacement") && line.contains("--variant 6"), "{line}");
        let mm: f64 =
            line.split(" mm from its nominal").next().and_then(|h| h.rsplit(' ').next()).unwrap().parse().unwrap();
        assert!((mm / true_mm - 1.0).abs() < 0.02, "{}: {mm} mm said, {true_mm} mm true", s.id);
        named += 1;
    }
    assert_eq!(named, 3);
    // The per-azimuth table says in words why it swings.
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("why they swing") && stdout.contains("tilted by"), "{stdout}");
}

#[test]
fn the_bench_pipeline_calibrates_with_a_process_per_stage_and_records_every_stream() {
    let dir = tempfile::tempdir().unwrap();
    let out = magpipe().args(["run"]).arg(repo("examples/pipelines/bench.toml")).arg("--out").arg(dir.path()).output();
    let out = out.expect("magpipe runs");
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{log}");
    // The clean default session needs no action: no warning.
    assert!(!log.contains("WARN"), "{log}");
    let c = Calibration::load(&dir.path().join("calibration.toml")).expect("written by the stage");
    assert!(c.closing_check.as_ref().is_some_and(|k| k.passed));
    assert_eq!(c.sensors.len(), 4);
    let m = crate::support::manifest(dir.path());
    // inspect reads the manifest back: the run, its status, no problem.
    let inspected = run_ok(magpipe().arg("inspect").arg(dir.path()));
    let head = format!("run {} of pipeline `bench`, complete (", m["run_id"].as_str().unwrap());
    assert!(inspected.contains(&head) && !inspected.contains("problem:"), "{inspected}");
    let processes: Vec<&str> = m["processes"].as_array().unwrap().iter().filter_map(|p| p["name"].as_str()).collect();
    for stage in ["bench", "precal", "base-locator", "relative-pose"] {
        assert!(processes.contains(&stage), "{stage} ran as its own process: {processes:?}");
    }
    for stream in ["raw", "precalibrated", "precal", "stops", "base", "pose"] {
        let parts = magpipe_pipeline::recorder::existing_parts(&dir.path().join(stream));
        assert!(!parts.is_empty(), "{stream} recorded");
        assert!(processes.contains(&format!("record:{stream}").as_str()), "{stream}'s recorder: {processes:?}");
    }
    // The source's progress, which the run's bar is drawn from, ends at
    // what was recorded, of the total it announced.
    let raw = m["streams"]["raw"]["frames"].as_u64().unwrap();
    let progress = magpipe_pipeline::progress::Progress::read(dir.path(), "bench").expect("a progress file");
    assert_eq!(progress, magpipe_pipeline::progress::Progress { frames: raw, total: raw });
}

#[test]
fn survey_pipeline_corrects_with_the_bench_calibration() {
    let dir = tempfile::tempdir().unwrap();
    let bench = dir.path().join("bench");
    run_ok(magpipe().args(["run"]).arg(repo("examples/pipelines/bench.toml")).arg("--out").arg(&bench));
    let pipeline = survey_pipeline(dir.path(), &bench.join("calibration.toml"));
    let survey = dir.path().join("survey");
    let printed = run_ok(magpipe().arg("run").arg(&pipeline).arg("--out").arg(&survey));
    let read = |stream: &str| -> Vec<magpipe_schemas::CorrectedFrame> {
        let mut out = Vec::new();
        for part in magpipe_pipeline::recorder::existing_parts(&survey.join(stream)) {
            out.extend(parquet::read_parquet::<magpipe_schemas::CorrectedFrame>(&part).unwrap().0);
        }
        out
    };
    let frames = read("corrected");
    let scenario = magpipe_twin::Scenario::load(&repo("examples/scenarios/survey-grid.toml")).unwrap();
    let mut only_survey = scenario.clone();
    only_survey.scenario.precal = None;
    only_survey.scenario.bench = None;
    let twin = magpipe_twin::Twin::new(only_survey).unwrap();
    assert_eq!(frames.len() as u64, twin.frame_count());
    assert!(
        frames.iter().enumerate().all(|(i, f)| f.seq == i as u64 && f.gradient_nt_per_m.iter().all(|g| g.is_finite()))
    );
    // Every frame placed on the map, in the same order.
    let mut geo: Vec<magpipe_schemas::GeoFrame> = Vec::new();
    for part in magpipe_pipeline::recorder::existing_parts(&survey.join("geo")) {
        geo.extend(parquet::read_parquet::<magpipe_schemas::GeoFrame>(&part).unwrap().0);
    }
    assert_eq!(geo.len(), frames.len());
    assert!(
        geo.iter()
            .zip(&frames)
            .all(|(g, f)| g.seq == f.seq && g.flags & magpipe_schemas::frame::flags::NAV_MISSING == 0)
    );
    // The four buried dipoles of the grid, each one point target within
    // 0.2 m (measured: 0.01–0.15 m with the bench's own calibration).
    let mut targets: Vec<magpipe_schemas::GeoTargetFrame> = Vec::new();
    for part in magpipe_pipeline::recorder::existing_parts(&survey.join("targets")) {
        targets.extend(parquet::read_parquet::<magpipe_schemas::GeoTargetFrame>(&part).unwrap().0);
    }
    let points: Vec<_> =
        targets.iter().filter(|t| t.quality & magpipe_schemas::target_quality::NOT_A_DIPOLE == 0).collect();
    let truth = &scenario.scenario.survey.as_ref().unwrap().targets;
    assert_eq!(points.len(), truth.len(), "{targets:?}");
    for d in truth {
        let d = nalgebra::Vector3::from(d.position_ned_m);
        let e =
            points.iter().map(|t| (nalgebra::Vector3::from(t.position_ned_m) - d).norm()).fold(f64::INFINITY, f64::min);
        assert!(e < 0.2, "dipole at {d}: nearest target {e:.2} m away");
    }
    // The pipe: one line, not targets, where it is within the acceptance's
    // 0.1 m across and in depth, 2° and 10 % in current, each within 3σ
    // (measured with the bench's own calibration: 15 mm in depth at 2σ,
    // 0.002°, 0.9 % in current).
    assert_eq!(targets.len(), points.len(), "the pipe's passes are the line's: {targets:?}");
    let mut lines: Vec<magpipe_schemas::GeoLineFrame> = Vec::new();
    for part in magpipe_pipeline::recorder::existing_parts(&survey.join("lines")) {
        lines.extend(parquet::read_parquet::<magpipe_schemas::GeoLineFrame>(&part).unwrap().0);
    }
    assert_eq!(lines.len(), 1, "{lines:?}");
    let (l, pipe) = (&lines[0], &scenario.scenario.survey.as_ref().unwrap().pipes[0]);
    let (a, b) = (nalgebra::Vector3::from(pipe.points_ned_m[0]), nalgebra::Vector3::from(pipe.points_ned_m[1]));
    let u = (b - a).normalize();
    let mid = (nalgebra::Vector3::from(l.a_ned_m) + nalgebra::Vector3::from(l.b_ned_m)) / 2.0;
    let off = mid - a - u * u.dot(&(mid - a));
    let across = off.dot(&nalgebra::Vector3::new(-u.y, u.x, 0.0).normalize());
    let azimuth = (l.azimuth_deg - u.y.atan2(u.x).to_degrees() + 90.0).rem_euclid(180.0) - 90.0;
    // The pipe runs at 100°, its current from the first point to the last.
    let current_error = l.current_a - pipe.current_a;
    let errors = [
        (across, l.across_sigma_m, 0.1),
        (off.z, l.down_sigma_m, 0.1),
        (azimuth, l.azimuth_sigma_deg, 2.0),
        (current_error, l.current_sigma_a, 0.1 * pipe.current_a),
    ];
    for (e, sigma, bound) in errors {
        assert!(e.abs() < bound && e.abs() < 3.0 * sigma, "{e} (σ {sigma}, bound {bound}): {l:?}");
    }
    assert_eq!(l.passes, 13, "{l:?}");
    // targets.geojson: RFC 7946, as the `geojson` package reads it: the
    // point targets as Points, the line as a LineString.
    let check = "import sys, geojson\nc = geojson.load(open(sys.argv[1]))\nassert c.is_valid, c.errors()\n\
        kinds = sorted(f.geometry.type for f in c.features)\nprint(' '.join(kinds))\n\
        for f in c.features:\n    for p in (f.geometry.coordinates if f.geometry.type == 'LineString' else [f.geometry.coordinates]):\n        \
        assert -180 <= p[0] <= 180 and -90 <= p[1] <= 90, p\n";
    let out = std::process::Command::new("python3")
        .args(["-c", check])
        .arg(survey.join("targets.geojson"))
        .output()
        .expect("python3 with the geojson package (pip install geojson, as .ci/run does)");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "LineString Point Point Point Point");
    // `inspect` describes any stream's part, a stream folder and a run.
    let corrected = magpipe_pipeline::recorder::existing_parts(&survey.join("corrected"));
    let text = run_ok(magpipe().arg("inspect").arg(&corrected[0]));
    assert!(text.contains("corrected_frame (1 parts)") && text.contains("0 gaps"), "{text}");
    assert!(text.contains("nss_nt_per_m") && text.contains("nT/m"), "{text}");
    let text = run_ok(magpipe().arg("inspect").arg(&survey));
    assert!(text.contains("of pipeline `survey`, complete"), "{text}");
    for stream in [
        "raw: raw_frame",
        "nav: nav_frame",
        "corrected: corrected_frame",
        "geo: geo_frame",
        "targets: geo_target",
        "lines: geo_line",
    ] {
        assert!(text.contains(stream), "{stream}: {text}");
    }
    let missing = magpipe().arg("inspect").arg(dir.path().join("nothere")).output().unwrap();
    let err = String::from_utf8_lossy(&missing.stderr);
    assert!(!missing.status.success() && err.contains("nothere: no such file or directory"), "{err}");
    // The run's own summary lists each point target on the map, and the
    // line.
    assert_eq!(printed.matches("(dipole, ").count(), points.len(), "{printed}");
    assert_eq!(printed.matches("are not dipoles").count(), 0, "{printed}");
    assert!(printed.contains("line 0 (source 0, 13 passes)"), "{printed}");
    let t = points[0];
    let line = format!("{:.7}° {:.7}°, north {:+.2} ± ", t.geodetic[0], t.geodetic[1], t.position_ned_m[0]);
    assert!(printed.contains(&line), "{line} in {printed}");
}

#[test]
fn a_new_calibration_file_takes_effect_at_a_frame_boundary_with_nothing_dropped() {
    use magpipe_correction::{Correction, Level};
    let dir = tempfile::tempdir().unwrap();
    let session = dir.path().join("session");
    run_ok(magpipe().arg("simulate").arg(repo("examples/scenarios/paper-bench.toml")).arg("--out").arg(&session));
    // Calibration A: estimated from the session; B: the session's truth.
    let cal = dir.path().join("calibration.toml");
    run_ok(magpipe().arg("calibrate").arg(&session).arg("--out").arg(&cal));
    let a = Calibration::load(&cal).unwrap();
    let b = Calibration::load(&session.join("truth.toml")).unwrap();
    assert_ne!(a.id, b.id);
    let pipeline = dir.path().join("reload.toml");
    std::fs::write(
        &pipeline,
        format!(
            "[pipeline]\nname = \"reload\"\nrecord = [\"corrected\"]\n\n[[stage]]\nname = \"replay\"\nkind = \"replay\"\noutputs = [\"raw\"]\nparams = {{ file = \"{}\", rate = \"recorded\", speed = 150 }}\n\n[[stage]]\nname = \"correct\"\nkind = \"correct\"\ninputs = [\"raw\"]\noutputs = [\"corrected\"]\nparams = {{ calibration = \"{}\", instrument = \"{}\" }}\n",
            session.join("raw.parquet").display(),
            cal.display(),
            session.join("instrument.toml").display()
        ),
    )
    .unwrap();
    let run = dir.path().join("run");
    let mut child = magpipe().arg("run").arg(&pipeline).arg("--out").arg(&run).spawn().unwrap();
    // Swap the file once the stage has started correcting (its log exists).
    let started = std::time::Instant::now();
    while !run.join("correct.calibrations.json").exists() && started.elapsed().as_secs() < 30 {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    std::thread::sleep(std::time::Duration::from_millis(500));
    let tmp = dir.path().join("calibration.toml.new");
    std::fs::copy(session.join("truth.toml"), &tmp).unwrap();
    std::fs::rename(&tmp, &cal).unwrap();
    assert!(child.wait().unwrap().success());
    let log: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("correct.calibrations.json")).unwrap()).unwrap();
    let entries = log.as_array().unwrap();
    assert_eq!(entries.len(), 2, "{log}");
    assert_eq!(
        (entries[0]["from_seq"].as_u64(), entries[0]["calibration_id"].as_str()),
        (Some(0), Some(a.id.as_str()))
    );
    let switch = entries[1]["from_seq"].as_u64().unwrap();
    assert_eq!(entries[1]["calibration_id"].as_str(), Some(b.id.as_str()));
    // The manifest says the same.
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["calibrations"]["correct"], log);
    // Every frame is there once, and each was corrected with the calibration
    // the log names for its seq.
    let mut frames: Vec<magpipe_schemas::CorrectedFrame> = Vec::new();
    for part in magpipe_pipeline::recorder::existing_parts(&run.join("corrected")) {
        frames.extend(parquet::read_parquet::<magpipe_schemas::CorrectedFrame>(&part).unwrap().0);
    }
    let (raw, _) = parquet::read_parquet::<RawFrame>(&session.join("raw.parquet")).unwrap();
    assert_eq!(frames.len(), raw.len());
    assert!(switch > 0 && (switch as usize) < raw.len(), "switch at {switch}");
    let inst = magpipe_schemas::instrument::Instrument::load(&session.join("instrument.toml")).unwrap();
    let (ca, cb) = (Correction::new(&a, &inst, Level::Full).unwrap(), Correction::new(&b, &inst, Level::Full).unwrap());
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.seq, i as u64);
        if i as u64 + 1 == switch || i as u64 == switch {
            let want = if (i as u64) < switch { ca.apply(&raw[i]) } else { cb.apply(&raw[i]) };
            assert_eq!(f.b_nt, want.b_nt, "frame {i}");
        }
    }
}
