//! The calibration as a chain of stage processes (`precal` → `base-locator`
//! → `relative-pose`): the same calibration file as `magpipe calibrate` (the
//! library in one process) on two sessions, every intermediate stream
//! recorded and consistent with the raw recording, a user's stage between
//! two calibration stages, and the DuckDB queries of docs/outputs.md.

use std::path::Path;
use std::time::Duration;

use crate::support::*;
use magpipe_pipeline::recorder::existing_parts;
use magpipe_schemas::io::parquet::read_parquet;
use magpipe_schemas::{PrecalRow, PrecalibratedFrame, RawFrame, Record, StopRow};
use nalgebra::Vector3;

const LONG: Duration = Duration::from_secs(180);

fn read_stream<R: Record>(dir: &Path) -> Vec<R> {
    let parts = existing_parts(dir);
    assert!(!parts.is_empty(), "{}: no parts", dir.display());
    parts.iter().flat_map(|p| read_parquet::<R>(p).unwrap().0).collect()
}

fn run_chain(dir: &Path, session: &Path, between: Option<&str>, record: &[&str]) -> std::path::PathBuf {
    let p = pipeline(dir, "chain", &calibration_chain(session, None, record, "", between));
    let mut run = Run::start(&p, &dir.join("run"), &[]);
    assert_eq!(run.wait(LONG), Some(0), "{}", run.log());
    assert_eq!(run.manifest()["status"], "complete");
    run.out.clone()
}

#[test]
fn the_chain_writes_the_library_calibration_on_the_default_and_the_harsh_session() {
    for scenario in ["paper-bench", "paper-bench-harsh"] {
        let tmp = tempfile::tempdir().unwrap();
        let session = simulate_scenario(tmp.path(), scenario);
        let library = library_calibration(&session, &repo("examples/scenarios/paper-instrument.toml"));
        let out = run_chain(tmp.path(), &session, None, &CHAIN_STREAMS);
        // Every value, bit for bit: the chain runs the library's code on
        // rows that carry every number whole.
        assert_eq!(calibration_values(&out.join("calibration.toml")), library, "{scenario}");
        for s in CHAIN_STREAMS {
            assert!(!existing_parts(&out.join(s)).is_empty(), "{scenario}: stream {s} recorded");
        }
    }
}

/// The pre-calibrated stream is the raw stream with the recorded solution
/// applied (docs/method.md eq. 5), frame for frame.
#[test]
fn every_intermediate_stream_follows_from_the_raw_recording() {
    let tmp = tempfile::tempdir().unwrap();
    let session = simulate_session(tmp.path());
    let out = run_chain(tmp.path(), &session, None, &CHAIN_STREAMS);
    let raw: Vec<RawFrame> = read_parquet(&session.join("raw.parquet")).unwrap().0;
    let pre: Vec<PrecalibratedFrame> = read_stream(&out.join("precalibrated"));
    let solution: Vec<PrecalRow> = read_stream(&out.join("precal"));
    assert_eq!(pre.len(), raw.len(), "every frame comes out");
    assert_eq!(solution.len(), 4);
    let mut checked = 0;
    for (r, p) in raw.iter().zip(&pre) {
        assert_eq!(r.seq, p.seq);
        for (k, s) in solution.iter().enumerate() {
            let c = magpipe_physics::sensor_model::TriangularCorrection { x: s.x };
            if !r.sensor_ok(k) {
                assert!(p.c_nt[k][0].is_nan(), "seq {}: an unusable sensor is NaN", r.seq);
                continue;
            }
            let want = c.matrix() * Vector3::from(r.b_nt[k]) - c.offset_nt();
            assert_eq!(Vector3::from(p.c_nt[k]), want, "seq {} sensor {k}", r.seq);
            assert!((p.misfit_nt[k] - (want.norm() - r.scalar_nt)).abs() < 1e-9);
            checked += 1;
        }
    }
    assert!(checked > 200_000, "{checked}");
    // The sweep's misfit after the pre-calibration is the noise (σ ≈ 1 nT
    // per component here), not the ~10³ nT of the passport conversion.
    let sweep: Vec<f64> =
        pre.iter().filter(|p| p.phase == magpipe_schemas::Phase::Precal as u8).map(|p| p.misfit_nt[0]).collect();
    let rms = (sweep.iter().map(|m| m * m).sum::<f64>() / sweep.len() as f64).sqrt();
    assert!(rms < 2.0, "sweep misfit RMS {rms} nT");
    // One row per stop and sensor slot, numbered from 0.
    let stops: Vec<StopRow> = read_stream(&out.join("stops"));
    assert_eq!(stops.len() % 4, 0);
    assert!(stops.iter().enumerate().all(|(i, s)| s.seq == i as u64 && s.stop as usize == i / 4));
}

/// A user's stage between `precal` and `base-locator`: a custom filter that
/// marks sensor 2 dropped out on every other frame. The base locator
/// reduces what that stage sent, not what `precal` sent.
#[test]
fn a_users_stage_between_precal_and_the_base_locator_is_what_the_locator_reads() {
    let tmp = tempfile::tempdir().unwrap();
    let session = simulate_session(tmp.path());
    let filter = format!(
        "[[stage]]\nname = \"thin\"\nkind = \"custom\"\ncommand = \"{}\"\ninput_type = \"precalibrated_frame\"\noutput_type = \"precalibrated_frame\"\ninputs = [\"precalibrated\"]\noutputs = [\"filtered\"]",
        example_stage("thin-sensor").display()
    );
    let streams = ["raw", "precalibrated", "filtered", "stops"];
    let out = run_chain(tmp.path(), &session, Some(&filter), &streams);
    let pre: Vec<PrecalibratedFrame> = read_stream(&out.join("precalibrated"));
    let filtered: Vec<PrecalibratedFrame> = read_stream(&out.join("filtered"));
    assert_eq!(filtered.len(), pre.len());
    assert!(filtered.iter().all(|f| f.seq % 2 == 0 || !f.c_nt[1][0].is_finite()), "the filter ran");
    // The stops the chain recorded are the reduction of the filtered frames.
    let inst =
        magpipe_schemas::instrument::Instrument::load(&repo("examples/scenarios/paper-instrument.toml")).unwrap();
    let reduce = |frames: &[PrecalibratedFrame]| {
        let mut r = magpipe_base_locator::reduction::BenchReducer::new(
            magpipe_base_locator::reduction::ReductionConfig::for_instrument(&inst),
        );
        frames.iter().for_each(|f| r.push(f));
        let ids: Vec<String> = inst.sensors.iter().map(|s| s.id.clone()).collect();
        magpipe_base_locator::rows::stop_rows(&r.finish().unwrap().0, &ids)
    };
    let recorded: Vec<StopRow> = read_stream(&out.join("stops"));
    let (of_filtered, of_precal) = (reduce(&filtered), reduce(&pre));
    assert_eq!(recorded.len(), of_filtered.len());
    assert!(recorded.iter().zip(&of_filtered).all(|(a, b)| same_bits(a, b)), "the locator read the filtered stream");
    let sensor2 = |rows: &[StopRow]| rows.iter().filter(|r| r.sensor_index == 1).map(|r| r.frames_used).sum::<u64>();
    assert!(sensor2(&recorded) * 10 < sensor2(&of_precal) * 6, "half of sensor 2's frames are gone from the stops");
    assert!(out.join("calibration.toml").exists());
}

/// Each query and snippet of docs/outputs.md runs on fresh runs (the chain,
/// then the survey corrected with its calibration) with DuckDB and pandas
/// and returns rows; together they read every stream of both pipelines.
#[test]
fn the_queries_and_snippets_of_the_outputs_guide_run_on_fresh_runs() {
    let probe = std::process::Command::new("python3").args(["-c", "import duckdb, pandas, pyarrow"]).status();
    assert!(
        probe.is_ok_and(|s| s.success()),
        "this test needs python3 with duckdb, pandas and pyarrow: pip install duckdb pandas pyarrow (as .ci/run does)"
    );
    let tmp = tempfile::tempdir().unwrap();
    let session = simulate_session(tmp.path());
    let chain = run_chain(tmp.path(), &session, None, &CHAIN_STREAMS);
    let survey_pipeline = survey_pipeline(tmp.path(), &chain.join("calibration.toml"));
    let mut run = Run::start(&survey_pipeline, &tmp.path().join("survey"), &[]);
    assert_eq!(run.wait(LONG), Some(0), "{}", run.log());
    let survey = run.out.clone();
    let run_of = |block: &str| {
        let of_survey = ["RUN/corrected", "RUN/nav", "RUN/geo", "RUN/targets", "RUN/lines", "RUN/manifest.json"]
            .iter()
            .any(|s| block.contains(s));
        if of_survey { survey.clone() } else { chain.clone() }
    };
    let guide = std::fs::read_to_string(repo("docs/outputs.md")).unwrap();
    let blocks = |lang: &str| -> Vec<String> {
        guide.split(&format!("```{lang}\n")).skip(1).filter_map(|b| b.split("```").next()).map(String::from).collect()
    };
    let (queries, snippets) = (blocks("sql"), blocks("python"));
    for s in CHAIN_STREAMS.iter().chain(&["corrected", "nav", "geo", "targets", "lines"]) {
        let on = |b: &String| b.contains(&format!("'RUN/{s}/")) || b.contains(&format!("\"RUN/{s}"));
        assert!(queries.iter().any(on), "docs/outputs.md has a query on {s}");
        assert!(snippets.iter().any(on), "docs/outputs.md has a pandas snippet on {s}");
    }
    let script = "import sys, duckdb\nrows = duckdb.sql(sys.argv[2].replace('RUN', sys.argv[1])).fetchall()\nassert rows, sys.argv[2]\n";
    for q in &queries {
        let r = std::process::Command::new("python3").args(["-c", script]).arg(run_of(q)).arg(q).output().unwrap();
        assert!(r.status.success(), "{q}\n{}", String::from_utf8_lossy(&r.stderr));
    }
    for snippet in &snippets {
        let code = snippet.replace("RUN", run_of(snippet).to_str().unwrap());
        let r = std::process::Command::new("python3").args(["-c", &code]).output().unwrap();
        assert!(r.status.success(), "{snippet}\n{}", String::from_utf8_lossy(&r.stderr));
        assert!(!r.stdout.is_empty(), "{snippet} printed nothing");
    }
}
