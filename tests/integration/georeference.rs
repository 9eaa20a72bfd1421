//! The world-frame stages as a pipeline: the twin's grid survey corrected
//! with its true calibration and joined with a navigation *file* recorded at
//! a tenth of the magnetic rate; and the same file on another clock, which
//! the run refuses naming both time ranges.

use crate::support;
use std::path::Path;
use std::time::Duration;

use crate::support::{Run, check_stream, correct_and_georeference, kill9, pipeline, repo};
use magpipe_schemas::GeoFrame;
use magpipe_schemas::frame::flags;
use magpipe_schemas::io::parquet::read_parquet;
use magpipe_twin::navigation::NavigationSimulator;
use magpipe_twin::{Scenario, Twin};
use nalgebra::Vector3;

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
{stages}"#,
        scenario = repo("examples/scenarios/survey-grid.toml").display(),
        nav = nav.display(),
        stages = correct_and_georeference(&cal, ""),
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
    // The lines, against the twin's: its 13, numbered in the order flown;
    // a baseline (2 m) in from each line's ends every frame has its own,
    // half a turn's radius beyond them none.
    let survey = twin.loaded.scenario.survey.as_ref().unwrap();
    let (spacing, length) = (survey.line_spacing_m, survey.line_length_m);
    let [n0, e0, _] = truth[0].position_ned_m;
    let wrong = geo
        .iter()
        .zip(&truth)
        .filter(|(g, t)| {
            let [n, e, _] = t.position_ned_m;
            let k = ((e - e0) / spacing).round();
            let on_line = (e - e0 - k * spacing).abs() < 0.25 && n > n0 + 2.0 && n < n0 + length - 2.0;
            let in_turn = n < n0 - spacing / 4.0 || n > n0 + length + spacing / 4.0;
            (on_line && g.line != k as u32 + 1) || (in_turn && g.line != 0)
        })
        .count();
    assert_eq!(wrong, 0, "frames on the wrong line");
    assert_eq!(geo.iter().map(|g| g.line).max(), Some(survey.lines as u32));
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

/// A long grid survey (13 lines of 1.2 km: 0.8·10⁶ frames) through
/// simulate → correct → georeference → targets (points and lines), every
/// stream but raw recorded; `georeference` and `targets` are killed with
/// SIGKILL at once, two thirds in.
#[test]
fn kill9_of_georeference_and_targets_late_in_a_long_survey_loses_nothing_and_changes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (scenario, twin, cal) = support::long_grid_survey(dir.path(), "long-grid-scenario", 1200.0);
    let n = twin.frame_count();
    let instrument = repo("examples/scenarios/survey-grid-instrument.toml");
    let text = format!(
        r#"[pipeline]
name = "long-grid"
record = ["nav", "corrected", "geo", "targets", "lines"]

[[stage]]
name = "survey"
kind = "simulate"
outputs = ["raw", "nav"]
params = {{ scenario = "{scenario}", phases = ["survey"] }}
{stages}
[[stage]]
name = "targets"
kind = "targets"
inputs = ["geo"]
outputs = ["targets", "lines"]
params = {{ instrument = "{instrument}", calibration = "{cal}" }}
"#,
        scenario = scenario.display(),
        stages = correct_and_georeference(&cal, ", date = \"2026-06-01\""),
        instrument = instrument.display(),
        cal = cal.display(),
    );
    let p = pipeline(dir.path(), "long-grid", &text);
    let mut run = Run::start(&p, &dir.path().join("run"), &[]);
    let deadline = std::time::Instant::now() + Duration::from_secs(300);
    while support::recorded_rows(&run.out.join("geo")) < 2 * n / 3 {
        assert!(run.child.try_wait().unwrap().is_none(), "the run ended early: {}", run.log());
        assert!(std::time::Instant::now() < deadline, "no progress: {}", run.log());
        std::thread::sleep(Duration::from_millis(20));
    }
    let pids = [run.pid("--stage", "georeference").unwrap(), run.pid("--stage", "targets").unwrap()];
    pids.into_iter().for_each(kill9);
    assert_eq!(run.wait(Duration::from_secs(300)), Some(0), "{}", run.log());
    let m = run.manifest();
    for stage in ["georeference", "targets"] {
        let p = m["processes"].as_array().unwrap().iter().find(|p| p["name"] == stage).unwrap();
        assert_eq!(p["restarts"].as_u64(), Some(1), "{stage}: {}", run.log());
    }
    // Every frame once, bit for bit what the library makes of the same
    // frames and navigation uninterrupted.
    let inst = &twin.loaded.instrument;
    let correction =
        magpipe_correction::Correction::new(&twin.truth_calibration(), inst, magpipe_correction::Level::Full).unwrap();
    let mut nav = NavigationSimulator::new(&twin).unwrap();
    let origin = magpipe_physics::geodesy::Geodetic::from_deg(55.75, 37.62, 150.0);
    let main_field =
        magpipe_georeference::MainField::new(&magpipe_physics::geodesy::LocalFrame::new(origin), "2026-06-01").unwrap();
    let geo = magpipe_georeference::Georeferencer {
        mounting: magpipe_georeference::Mounting::from_spec(&inst.navigation),
        main_field: Some(main_field),
    };
    let mut join = magpipe_georeference::Join::new(geo, magpipe_georeference::NavTrack::empty(Some(origin)));
    let mut expected: Vec<GeoFrame> = Vec::new();
    let done: Result<(), std::convert::Infallible> = twin.generate(4096, |raw, truth| {
        let rows = nav.rows(truth);
        join.push_nav(&rows, &mut expected).unwrap();
        join.push_frames(&raw.iter().map(|f| correction.apply(f)).collect::<Vec<_>>(), &mut expected);
        Ok(())
    });
    let Ok(()) = done;
    join.finish(&mut expected).unwrap();
    // Numbered as the stage numbers them (the same lines whatever the batches).
    let mut lines = magpipe_georeference::LineTracker::new(magpipe_georeference::LineConfig::default());
    let mut numbered = Vec::with_capacity(expected.len());
    lines.push(&expected, &mut numbered);
    lines.finish(&mut numbered);
    let expected = numbered;
    assert_eq!(expected.len() as u64, n);
    check_stream(&run.out.join("geo"), n, |seq| expected[seq as usize]).unwrap();
    // And the targets from them: the four dipoles, once each.
    let mut targets: Vec<magpipe_schemas::GeoTargetFrame> = Vec::new();
    for part in magpipe_pipeline::recorder::existing_parts(&run.out.join("targets")) {
        targets.extend(read_parquet::<magpipe_schemas::GeoTargetFrame>(&part).unwrap().0);
    }
    let points = targets.iter().filter(|t| t.quality & magpipe_schemas::target_quality::NOT_A_DIPOLE == 0);
    assert_eq!(points.count(), twin.targets.len(), "{targets:?}");
    // The pipe: one line, from every survey line.
    let mut lines: Vec<magpipe_schemas::GeoLineFrame> = Vec::new();
    for part in magpipe_pipeline::recorder::existing_parts(&run.out.join("lines")) {
        lines.extend(read_parquet::<magpipe_schemas::GeoLineFrame>(&part).unwrap().0);
    }
    assert_eq!(lines.len(), 1, "{lines:?}");
    assert_eq!(lines[0].passes, 13, "{lines:?}");
    // Bit for bit those of the uninterrupted frames.
    use magpipe_georeference::targets::{MergeConfig, WorldFitConfig, WorldLocator, target_frames};
    let fit = WorldFitConfig::for_calibration(inst, &twin.truth_calibration());
    let mut locator = WorldLocator::new(magpipe_locate::LocateConfig::default(), fit);
    expected.iter().for_each(|f| locator.push(f));
    locator.finish();
    let cfg = MergeConfig::default();
    let found = locator.targets(&cfg);
    let want = target_frames(&found.targets, &cfg);
    assert_eq!(targets.len(), want.len());
    assert!(targets.iter().zip(&want).all(|(a, b)| support::same_bits(a, b)), "{targets:?}\n{want:?}");
    let want = magpipe_georeference::line_sources::line_frames(&found.lines);
    assert!(
        lines.len() == want.len() && lines.iter().zip(&want).all(|(a, b)| support::same_bits(a, b)),
        "{lines:?}\n{want:?}"
    );
}

/// A live GNSS/INS over TCP (`acquire-nav`): every row it sends recorded
/// once, a row it skipped counted as lost at the source (the run exits 3),
/// a broken line counted and named.
#[test]
fn a_live_ins_over_tcp_is_recorded_row_for_row_with_its_own_gaps_counted() {
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    let twin = twin();
    let mut sim = NavigationSimulator::new(&twin).unwrap();
    let (_, truth) = twin.generate_all();
    let rows = sim.rows(&truth);
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let p = pipeline(
        dir.path(),
        "ins",
        &format!(
            "[pipeline]\nname = \"ins\"\nrecord = [\"nav\"]\n\n[[stage]]\nname = \"ins\"\nkind = \"acquire-nav\"\noutputs = [\"nav\"]\nparams = {{ listen = \"127.0.0.1:{port}\" }}\n"
        ),
    );
    let mut run = Run::start(&p, &dir.path().join("run"), &[]);
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    let mut sock = loop {
        match std::net::TcpStream::connect(("127.0.0.1", port)) {
            Ok(s) => break s,
            Err(_) if std::time::Instant::now() < deadline => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => panic!("acquire-nav never listened: {e}"),
        }
    };
    writeln!(sock, "{}", magpipe_schemas::io::csv::header_line::<magpipe_schemas::NavFrame>()).unwrap();
    let mut sent = Vec::new();
    for (i, r) in rows.iter().enumerate() {
        if i == 500 {
            writeln!(sock, "7,not-a-time,broken").unwrap();
        }
        if i == 900 {
            continue; // the INS skipped a row: its counter jumps
        }
        writeln!(sock, "{}", magpipe_schemas::io::csv::frame_line(r)).unwrap();
        sent.push(*r);
    }
    drop(sock);
    // A row lost before magpipe: the run says so and does not exit 0.
    assert_eq!(run.wait(Duration::from_secs(60)), Some(3), "{}", run.log());
    assert!(run.log().contains("`ins`: the instrument's own counter skipped 1 frames"), "{}", run.log());
    let mut got: Vec<magpipe_schemas::NavFrame> = Vec::new();
    for part in magpipe_pipeline::recorder::existing_parts(&run.out.join("nav")) {
        got.extend(read_parquet::<magpipe_schemas::NavFrame>(&part).unwrap().0);
    }
    assert_eq!(got.len(), sent.len());
    for (i, (g, s)) in got.iter().zip(&sent).enumerate() {
        assert_eq!(g.seq, i as u64, "the stream counts the rows it received");
        assert!(g.t_s == s.t_s && g.geodetic == s.geodetic && g.attitude_deg == s.attitude_deg, "row {i}");
    }
    let log = run.log();
    assert!(log.contains("malformed line skipped") && log.contains("7,not-a-time,broken"), "{log}");
    let m = run.manifest();
    let s = m["stages"].as_array().unwrap().iter().find(|s| s["name"] == "ins").unwrap();
    assert_eq!(s["report"]["counters"]["malformed_lines"].as_u64(), Some(1), "{s}");
    assert_eq!(s["report"]["counters"][magpipe_pipeline::manifest::LOST_AT_SOURCE].as_u64(), Some(1), "{s}");
}
