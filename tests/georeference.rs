//! The world-frame stages as a pipeline: the twin's grid survey corrected
//! with its true calibration and joined with a navigation *file* recorded at
//! a tenth of the magnetic rate; and the same file on another clock, which
//! the run refuses naming both time ranges.

mod support;

use std::path::Path;
use std::time::Duration;

use magpipe_schemas::GeoFrame;
use magpipe_schemas::frame::flags;
use magpipe_schemas::io::parquet::read_parquet;
use magpipe_twin::navigation::NavigationSimulator;
use magpipe_twin::{Scenario, Twin};
use nalgebra::Vector3;
use support::{Run, pipeline, repo};

/// The grid's survey only, its INS at 10 Hz and without noise.
fn twin() -> Twin {
    let mut l = Scenario::load(&repo("examples/scenarios/survey-grid.toml")).unwrap();
    l.scenario.precal = None;
    l.scenario.bench = None;
    let nav = l.scenario.survey.as_mut().unwrap().navigation.as_mut().unwrap();
    nav.rate_hz = 10.0;
    nav.position_noise_m = 0.0;
    nav.attitude_noise_deg = 0.0;
    Twin::new(l).unwrap()
}

/// The navigation as a CSV file with only its own columns, `t_s` shifted
/// by `offset_s`.
fn write_nav(twin: &Twin, path: &Path, offset_s: f64) {
    let mut sim = NavigationSimulator::new(twin).unwrap();
    let (_, truth) = twin.generate_all();
    let mut csv = String::from("t_s,lat_deg,lon_deg,height_m,roll_deg,pitch_deg,heading_deg\n");
    for r in sim.rows(&truth) {
        let [lat, lon, h] = r.geodetic;
        let [roll, pitch, heading] = r.attitude_deg;
        csv += &format!("{},{lat:.12},{lon:.12},{h:.6},{roll:.9},{pitch:.9},{heading:.9}\n", r.t_s + offset_s);
    }
    std::fs::write(path, csv).unwrap();
}

fn survey_pipeline(dir: &Path, twin: &Twin, nav: &Path) -> std::path::PathBuf {
    let cal = dir.join("truth.toml");
    twin.truth_calibration().save(&cal).unwrap();
    let instrument = repo("examples/scenarios/survey-grid-instrument.toml");
    let text = format!(
        r#"[pipeline]
name = "survey-nav-file"
record = ["geo"]

[[stage]]
name = "survey"
kind = "simulate"
outputs = ["raw"]
params = {{ scenario = "{scenario}", phases = ["survey"] }}

[[stage]]
name = "ins"
kind = "navigation"
outputs = ["nav"]
params = {{ file = "{nav}" }}

[[stage]]
name = "correct"
kind = "correct"
inputs = ["raw"]
outputs = ["corrected"]
params = {{ calibration = "{cal}", instrument = "{instrument}" }}

[[stage]]
name = "georeference"
kind = "georeference"
inputs = ["corrected", "nav"]
outputs = ["geo"]
params = {{ instrument = "{instrument}", origin_deg = [55.75, 37.62, 150.0] }}
"#,
        scenario = repo("examples/scenarios/survey-grid.toml").display(),
        nav = nav.display(),
        cal = cal.display(),
        instrument = instrument.display(),
    );
    pipeline(dir, "survey-nav-file", &text)
}

#[test]
fn a_navigation_file_at_a_tenth_of_the_rate_places_every_frame_and_another_clock_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let twin = twin();
    let nav = dir.path().join("ins.csv");
    write_nav(&twin, &nav, 0.0);
    let p = survey_pipeline(dir.path(), &twin, &nav);
    let mut run = Run::start(&p, &dir.path().join("run"), &[]);
    assert_eq!(run.wait(Duration::from_secs(300)), Some(0), "{}", run.log());
    let mut geo: Vec<GeoFrame> = Vec::new();
    for part in magpipe_pipeline::recorder::existing_parts(&run.out.join("geo")) {
        geo.extend(read_parquet::<GeoFrame>(&part).unwrap().0);
    }
    assert_eq!(geo.len() as u64, twin.frame_count());
    assert!(geo.iter().enumerate().all(|(i, g)| g.seq == i as u64 && g.flags & flags::NAV_MISSING == 0));
    // Against the twin's truth: the array centre where it was (the 10 Hz
    // navigation interpolated through half-circle turns: the h²/8 of a
    // 4 m/s² turn is 5 mm).
    let (_, truth) = twin.generate_all();
    let centre_m = twin.sensors.iter().map(|s| s.position_m).sum::<Vector3<f64>>() / 4.0;
    let worst = geo
        .iter()
        .zip(&truth)
        .map(|(g, t)| {
            let [h, p, r] = t.attitude_deg.map(f64::to_radians);
            let at = Vector3::from(t.position_ned_m)
                + magpipe_physics::rotation::from_heading_pitch_roll(h, p, r) * centre_m;
            (Vector3::from(g.position_ned_m) - at).norm()
        })
        .fold(0.0, f64::max);
    eprintln!("largest position error {:.2} mm", worst * 1e3);
    assert!(worst < 0.008, "{worst} m");
    // The same navigation an hour and a bit late: no frame overlaps it.
    write_nav(&twin, &nav, 5000.0);
    let mut late = Run::start(&p, &dir.path().join("late"), &[]);
    let code = late.wait(Duration::from_secs(300));
    let log = late.log();
    assert!(code.is_some_and(|c| c != 0), "a run on two clocks must fail: {log}");
    let (first, last) = (truth[0].t_s, truth[truth.len() - 1].t_s);
    for range in [format!("{first:.3}–{last:.3} s"), format!("{:.3}–", 5000.0 + first)] {
        assert!(log.contains(&range), "{range} in {log}");
    }
    assert!(log.contains("same clock"), "{log}");
}
