//! The `grid` kind at the end of a survey pipeline, killed with SIGKILL two
//! thirds into a long survey: the run ends 0, the stage restarted once, and
//! its maps are byte for byte those `magpipe grid` makes from the recorded
//! `geo` stream afterwards (the sink, its restart reading the stream back,
//! and the command are one computation); `magpipe export` writes a record
//! per frame of it.

use std::time::Duration;

use crate::support::{self, Run, correct_and_georeference, kill9, pipeline};

#[test]
fn kill9_of_grid_late_in_a_survey_gives_the_maps_of_the_recording() {
    let dir = tempfile::tempdir().unwrap();
    let (scenario, twin, cal) = support::long_grid_survey(dir.path(), "grid-scenario", 150.0);
    let n = twin.frame_count();
    let text = format!(
        r#"[pipeline]
name = "grid"
record = ["geo"]

[[stage]]
name = "survey"
kind = "simulate"
outputs = ["raw", "nav"]
params = {{ scenario = "{scenario}", phases = ["survey"] }}
{stages}
[[stage]]
name = "grid"
kind = "grid"
inputs = ["geo"]
"#,
        scenario = scenario.display(),
        stages = correct_and_georeference(&cal, ", date = \"2026-06-01\""),
    );
    let p = pipeline(dir.path(), "grid", &text);
    let mut run = Run::start(&p, &dir.path().join("run"), &[]);
    let deadline = std::time::Instant::now() + Duration::from_secs(300);
    while support::recorded_rows(&run.out.join("geo")) < 2 * n / 3 {
        assert!(run.child.try_wait().unwrap().is_none(), "the run ended early: {}", run.log());
        assert!(std::time::Instant::now() < deadline, "no progress: {}", run.log());
        std::thread::sleep(Duration::from_millis(20));
    }
    kill9(run.pid("--stage", "grid").unwrap());
    assert_eq!(run.wait(Duration::from_secs(300)), Some(0), "{}", run.log());
    let m = run.manifest();
    let grid = m["processes"].as_array().unwrap().iter().find(|p| p["name"] == "grid").unwrap();
    assert_eq!(grid["restarts"].as_u64(), Some(1), "{}", run.log());
    let again = dir.path().join("again");
    let out =
        std::process::Command::new(support::exe()).arg("grid").arg(&run.out).arg("--out").arg(&again).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "magpipe grid: {text}");
    let out = text;
    assert!(out.contains("13 lines 2.00 m apart"), "{out}");
    // The line data of the same recording, every frame a record.
    let export = dir.path().join("export");
    let out = std::process::Command::new(support::exe())
        .args(["export"])
        .arg(&run.out)
        .args(["--format", "csv", "--out"])
        .arg(&export)
        .output()
        .unwrap();
    assert!(out.status.success(), "magpipe export: {}", String::from_utf8_lossy(&out.stderr));
    let csv = std::fs::read_to_string(export.join("geo.csv")).unwrap();
    assert_eq!(csv.lines().count() as u64, n + 1, "a header and a record per frame");
    for (name, _) in magpipe_grid::QUANTITIES {
        let file = format!("{name}.tif");
        let live = std::fs::read(run.out.join("maps").join(&file)).unwrap();
        let made = std::fs::read(again.join(&file)).unwrap();
        assert!(live.len() > 1000, "{file}: {} bytes", live.len());
        assert!(live == made, "{file}: the killed run's map differs from the recording's");
    }
}
