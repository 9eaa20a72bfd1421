//! `magpipe reprocess`: an archive of recorded survey runs corrected part by
//! part on all cores gives, bit for bit, what the live `correct` stage
//! recorded; killed with SIGKILL and run again it redoes only what it had
//! not finished and ends with the uninterrupted output; another
//! calibration redoes every part; a run that recorded its navigation is
//! also placed on the map, bit for bit as its live `georeference` stage did.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use crate::support::{Run, correct_and_georeference, correct_stage, exe, kill9, pipeline, repo, same_bits};
use magpipe_schemas::frame::flags;
use magpipe_schemas::io::parquet::read_parquet;
use magpipe_schemas::{CorrectedFrame, GeoFrame, Record};
use magpipe_twin::{Scenario, Twin};

/// The twin's calibration of the grid survey, saved in `dir`; and the
/// grid's instrument.
fn truth(dir: &Path) -> (PathBuf, PathBuf) {
    let mut l = Scenario::load(&repo("examples/scenarios/survey-grid.toml")).unwrap();
    l.scenario.precal = None;
    l.scenario.bench = None;
    let cal = dir.join("truth.toml");
    Twin::new(l).unwrap().truth_calibration().save(&cal).unwrap();
    (cal, repo("examples/scenarios/survey-grid-instrument.toml"))
}

/// The grid survey (seed `seed`) run live into `run_dir`, parts of 2048
/// rows: raw and corrected with `cal` recorded, and with `georeference`
/// also the navigation and the geo stream (origin 55.75° N 37.62° E, the
/// main field of 2026-06-01).
fn record_survey(dir: &Path, run_dir: &Path, cal: &Path, seed: u64, georeference: bool) {
    let (record, outputs, stages) = if georeference {
        (
            r#""raw", "nav", "corrected", "geo""#,
            r#""raw", "nav""#,
            correct_and_georeference(cal, r#", date = "2026-06-01""#),
        )
    } else {
        (r#""raw", "corrected""#, r#""raw""#, correct_stage(cal))
    };
    let text = format!(
        r#"[pipeline]
name = "survey"
record = [{record}]
part_rows = 2048

[[stage]]
name = "survey"
kind = "simulate"
outputs = [{outputs}]
params = {{ scenario = "{scenario}", phases = ["survey"], seed = {seed} }}
{stages}"#,
        scenario = repo("examples/scenarios/survey-grid.toml").display(),
    );
    let p = pipeline(dir, &format!("survey{seed}"), &text);
    std::fs::create_dir_all(run_dir.parent().unwrap()).unwrap();
    let mut r = Run::start(&p, run_dir, &[]);
    assert_eq!(r.wait(Duration::from_secs(300)), Some(0), "{}", r.log());
}

/// Two recorded survey runs (raw and live-corrected) under `archive`, with
/// the twin's calibration: `(archive, calibration, instrument)`.
fn archive(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let (cal, instrument) = truth(dir);
    let archive = dir.join("season");
    for (run, seed) in [("day1/line-a", 1), ("day2", 2)] {
        record_survey(dir, &archive.join(run), &cal, seed, false);
    }
    (archive, cal, instrument)
}

/// `magpipe reprocess`; without `instrument`, the one the runs carry.
fn reprocess(archive: &Path, cal: &Path, instrument: Option<&Path>, out: &Path, jobs: &str) -> Command {
    let mut c = Command::new(exe());
    c.arg("reprocess").arg(archive).arg("--calibration").arg(cal);
    if let Some(i) = instrument {
        c.arg("--instrument").arg(i);
    }
    c.arg("--out").arg(out).args(["--jobs", jobs]);
    c
}

fn frames<R: Record>(dir: &Path) -> Vec<R> {
    magpipe_pipeline::recorder::existing_parts(dir).iter().flat_map(|p| read_parquet(p).unwrap().0).collect()
}

fn manifest(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("reprocess.json")).unwrap()).unwrap()
}

fn skipped(m: &serde_json::Value) -> usize {
    m["parts"].as_array().unwrap().iter().filter(|p| p["skipped"] == true).count()
}

#[test]
fn an_archive_reprocessed_in_parallel_equals_the_live_correction_and_resumes_after_a_kill() {
    let dir = tempfile::tempdir().unwrap();
    let (archive, cal, instrument) = archive(dir.path());
    let runs = ["day1/line-a", "day2"];

    // Uninterrupted, on two cores: what the live stage recorded, bit for bit.
    let whole = dir.path().join("whole");
    let ok = reprocess(&archive, &cal, Some(&instrument), &whole, "2").output().unwrap();
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    let m = manifest(&whole);
    let parts = m["parts"].as_array().unwrap().len();
    assert!(parts >= 30, "{parts} parts");
    assert_eq!(skipped(&m), 0);
    assert_eq!(m["calibration_sha256"], magpipe_schemas::provenance::sha256_file(&cal).unwrap());
    for run in runs {
        let live: Vec<CorrectedFrame> = frames(&archive.join(run).join("corrected"));
        let again: Vec<CorrectedFrame> = frames(&whole.join(run).join("corrected"));
        assert!(!live.is_empty() && live.len() == again.len(), "{run}: {} against {}", again.len(), live.len());
        assert!(live.iter().zip(&again).all(|(a, b)| same_bits(a, b)), "{run}: differs from the live correction");
    }

    // Killed with SIGKILL after a few parts, on one core; then run again.
    let resumed = dir.path().join("resumed");
    let mut child = reprocess(&archive, &cal, Some(&instrument), &resumed, "1").spawn().unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    let written = || {
        runs.iter().map(|r| magpipe_pipeline::recorder::existing_parts(&resumed.join(r).join("corrected")).len()).sum()
    };
    while written() < 4 {
        assert!(child.try_wait().unwrap().is_none(), "it finished before it could be killed");
        assert!(Instant::now() < deadline);
        std::thread::sleep(Duration::from_millis(2));
    }
    kill9(child.id() as i32);
    child.wait().unwrap();
    let before: usize = written();
    assert!(before < parts, "killed after {before} of {parts} parts");
    assert!(!resumed.join("reprocess.json").exists());
    let ok = reprocess(&archive, &cal, Some(&instrument), &resumed, "2").output().unwrap();
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    let m = manifest(&resumed);
    assert_eq!(skipped(&m), before, "the parts written before the kill are skipped, the rest done");
    for run in runs {
        let a: Vec<CorrectedFrame> = frames(&whole.join(run).join("corrected"));
        let b: Vec<CorrectedFrame> = frames(&resumed.join(run).join("corrected"));
        assert!(a.len() == b.len() && a.iter().zip(&b).all(|(x, y)| same_bits(x, y)), "{run}: resumed differs");
        // No half-written part is left.
        let left = std::fs::read_dir(resumed.join(run).join("corrected")).unwrap().flatten();
        assert!(left.into_iter().all(|e| !e.file_name().to_string_lossy().ends_with(".partial")));
    }

    // Another calibration: nothing is skipped. No instrument given: the
    // one each run carries (RUN/inputs/), copied when it was recorded.
    let other = dir.path().join("other.toml");
    let text = std::fs::read_to_string(&cal).unwrap();
    std::fs::write(&other, format!("{text}\n# reissued\n")).unwrap();
    let inst = magpipe_schemas::instrument::Instrument::load(&instrument).unwrap();
    for run in runs {
        for stage in ["correct", "survey"] {
            // Resolved (its base merged in): it reads alone.
            let copy = archive.join(run).join(format!("inputs/{stage}.instrument.toml"));
            let carried = magpipe_schemas::instrument::Instrument::load(&copy).unwrap();
            assert_eq!(carried, inst, "{}", copy.display());
        }
    }
    let ok = reprocess(&archive, &other, None, &resumed, "2").output().unwrap();
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    assert_eq!(skipped(&manifest(&resumed)), 0);
    for run in runs {
        let a: Vec<CorrectedFrame> = frames(&whole.join(run).join("corrected"));
        let b: Vec<CorrectedFrame> = frames(&resumed.join(run).join("corrected"));
        assert!(a.len() == b.len() && a.iter().zip(&b).all(|(x, y)| same_bits(x, y)), "{run}: carried instrument");
    }
    // Runs without navigation get no geo stream.
    assert!(!whole.join(runs[0]).join("geo").exists());
}

#[test]
fn a_run_with_its_navigation_is_placed_on_the_map_as_the_live_georeference_stage_did() {
    let dir = tempfile::tempdir().unwrap();
    let (cal, instrument) = truth(dir.path());
    let archive = dir.path().join("season");
    record_survey(dir.path(), &archive.join("day1"), &cal, 1, true);

    let out = dir.path().join("out");
    let ok = reprocess(&archive, &cal, Some(&instrument), &out, "2").output().unwrap();
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    let live: Vec<GeoFrame> = frames(&archive.join("day1/geo"));
    let again: Vec<GeoFrame> = frames(&out.join("day1/geo"));
    assert!(!live.is_empty() && live.len() == again.len(), "{} against {}", again.len(), live.len());
    assert!(live.iter().zip(&again).all(|(a, b)| same_bits(a, b)), "differs from the live georeference");
    // Its lines too, numbered across the parts.
    let lines: std::collections::BTreeSet<u32> = live.iter().map(|g| g.line).filter(|&l| l > 0).collect();
    assert!(lines.len() >= 2, "lines {lines:?}");
    // Its positions are real ones: the main field and the anomaly are there.
    let placed = live.iter().filter(|g| g.flags & flags::NAV_MISSING == 0).count();
    assert!(placed > live.len() / 2 && live.iter().any(|g| g.anomaly_total_nt.is_finite()), "{placed} placed");
    let m = manifest(&out);
    let nav = &m["runs"][0]["navigation"];
    assert_eq!(nav["origin_deg"], serde_json::json!([55.75, 37.62, 150.0]), "{m}");
    assert_eq!(nav["date"], "2026-06-01", "{m}");
    let without: u64 = m["parts"].as_array().unwrap().iter().map(|p| p["without_position"].as_u64().unwrap()).sum();
    assert_eq!(without as usize, live.len() - placed, "{m}");

    // Again: every part skipped, its count kept.
    let ok = reprocess(&archive, &cal, Some(&instrument), &out, "2").output().unwrap();
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    let m2 = manifest(&out);
    assert_eq!(skipped(&m2), m2["parts"].as_array().unwrap().len());
    let without2: u64 = m2["parts"].as_array().unwrap().iter().map(|p| p["without_position"].as_u64().unwrap()).sum();
    assert_eq!(without2, without);
    // Another navigation (its origin moved in the run's pipeline): every
    // geo part redone, placed elsewhere.
    let copy = archive.join("day1/.magpipe/pipeline.toml");
    let moved = std::fs::read_to_string(&copy).unwrap().replace("55.75, 37.62", "55.76, 37.62");
    std::fs::write(&copy, moved).unwrap();
    let ok = reprocess(&archive, &cal, Some(&instrument), &out, "2").output().unwrap();
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    assert_eq!(skipped(&manifest(&out)), 0);
    let moved: Vec<GeoFrame> = frames(&out.join("day1/geo"));
    let k = live.iter().position(|g| g.flags & flags::NAV_MISSING == 0).unwrap();
    let dn = live[k].position_ned_m[0] - moved[k].position_ned_m[0];
    assert!((dn - 1113.4).abs() < 2.0, "0.01° of latitude further north moves the survey {dn} m south of it");
}

#[test]
fn an_archive_without_raw_parts_is_refused_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dir.path().join("day1/corrected")).unwrap();
    let any = dir.path().join("cal.toml");
    let out = reprocess(dir.path(), &any, Some(&any), &dir.path().join("o"), "1").output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(&dir.path().display().to_string()) && err.contains("no recorded raw parts"), "{err}");
}
