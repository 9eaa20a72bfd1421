//! The reports of the README's main command, opened in a real browser:
//! headless Chromium (Debian's `chromium`; `.ci/run` installs it) loads each
//! page without console errors, and a screenshot of every figure shows data
//! drawn in it, not only axes. The numbers on the page are the files'.

use crate::support;
use std::path::{Path, PathBuf};
use std::process::Command;

use crate::support::{exe, repo};
use magpipe_schemas::GeoTargetFrame;
use magpipe_schemas::calibration::Calibration;
use magpipe_schemas::io::parquet::read_parquet;

/// Data pixels in a screenshot of a survey map (the smaller of the two).
const MAP_PIXELS: usize = 105_000;

fn run_ok(cmd: &mut Command) -> (String, String) {
    let out = cmd.output().expect("magpipe runs");
    let (stdout, stderr) =
        (String::from_utf8_lossy(&out.stdout).into_owned(), String::from_utf8_lossy(&out.stderr).into_owned());
    assert!(out.status.success(), "{stdout}\n{stderr}");
    (stdout, stderr)
}

fn chromium() -> Command {
    let exe = ["chromium", "chromium-browser"]
        .into_iter()
        .find(|c| Command::new(c).arg("--version").output().is_ok_and(|o| o.status.success()))
        .expect("headless Chromium is needed for this test: install Debian's `chromium` (.ci/run does)");
    let mut c = Command::new(exe);
    // Flags for a machine without network or display (a closed sandbox).
    c.args([
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--enable-logging=stderr",
        "--v=0",
    ]);
    c
}

/// Screenshot of `page` at `size`; Chromium's log is returned beside it.
fn screenshot(
    page: &Path,
    size: (u32, u32),
    profile: &Path,
) -> (png::Decoder<std::io::BufReader<std::fs::File>>, String) {
    let shot = page.with_extension("png");
    let out = chromium()
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg(format!("--window-size={},{}", size.0, size.1))
        .arg(format!("--screenshot={}", shot.display()))
        .arg(format!("file://{}", page.display()))
        .output()
        .expect("chromium runs");
    let log = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success() && shot.is_file(), "no screenshot of {}: {log}", page.display());
    (png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&shot).unwrap())), log)
}

/// Pixels of a saturated colour (the data's; axes, grid and text are grey
/// or black).
fn coloured_pixels(decoder: png::Decoder<std::io::BufReader<std::fs::File>>) -> usize {
    let mut reader = decoder.read_info().expect("a PNG");
    let mut buf = vec![0; reader.output_buffer_size().expect("a size")];
    let info = reader.next_frame(&mut buf).expect("a frame");
    let channels = info.color_type.samples();
    buf[..info.buffer_size()]
        .chunks(channels)
        .filter(|p| {
            let (max, min) = (p[..3].iter().max().unwrap(), p[..3].iter().min().unwrap());
            max - min > 60
        })
        .count()
}

/// Every `<figure class="plot">` of a report, each as a page of its own.
fn figures(report: &str, dir: &Path, name: &str) -> Vec<PathBuf> {
    report
        .split("<figure class=\"plot\">")
        .skip(1)
        .enumerate()
        .map(|(i, rest)| {
            let svg = &rest[..rest.find("</figure>").expect("a closed figure")];
            let path = dir.join(format!("{name}-{i:02}.html"));
            std::fs::write(&path, format!("<!DOCTYPE html><html><body style=\"margin:0\">{svg}</body></html>"))
                .unwrap();
            path
        })
        .collect()
}

#[test]
fn the_main_command_ends_with_a_short_summary_and_two_reports_that_a_browser_draws() {
    let dir = tempfile::tempdir().unwrap();
    let bench = dir.path().join("bench");
    let (bench_out, bench_err) =
        run_ok(Command::new(exe()).arg("run").arg(repo("examples/pipelines/bench.toml")).arg("--out").arg(&bench));
    let pipeline = support::survey_pipeline(dir.path(), &bench.join("calibration.toml"));
    let survey = dir.path().join("survey");
    let (survey_out, survey_err) = run_ok(Command::new(exe()).arg("run").arg(&pipeline).arg("--out").arg(&survey));
    // The console: no warning on the clean default, a summary each, the
    // calibration's verdict and the two report paths.
    for (out, err) in [(&bench_out, &bench_err), (&survey_out, &survey_err)] {
        assert!(!err.contains("WARN") && !err.contains("\u{1b}["), "a warning or colour codes: {err}");
        // The survey's: the run, six streams, four targets and a line, four
        // stages' INFO lines, the report.
        assert!(out.lines().count() + err.lines().count() <= 18, "{out}{err}");
    }
    let cal = Calibration::load(&bench.join("calibration.toml")).unwrap();
    assert!(bench_out.contains(&format!("calibration {}: closing check PASSED", cal.id)), "{bench_out}");
    for run in [&bench, &survey] {
        assert!(
            [&bench_out, &survey_out]
                .iter()
                .any(|o| o.contains(&format!("report {}", run.join("report.html").display())))
        );
    }
    let bench_page = std::fs::read_to_string(bench.join("report.html")).unwrap();
    let survey_page = std::fs::read_to_string(survey.join("report.html")).unwrap();
    // Self-contained: nothing for the browser to fetch (the SVG's xmlns is
    // a name, not an address).
    for page in [&bench_page, &survey_page] {
        for fetch in ["src=", "href=", "url(", "<link", "@import", "<script"] {
            assert!(!page.contains(fetch), "the page has {fetch}");
        }
    }
    // The numbers are the files': the verdict's figures, every target.
    let held = cal.closing_check.as_ref().and_then(|c| c.held_out.as_ref()).expect("a held-out check");
    assert!(bench_page.contains(&format!("χ²/dof {:.2} (limit {:.2})", held.chi2_per_dof, held.chi2_per_dof_limit)));
    let mut targets: Vec<GeoTargetFrame> = Vec::new();
    for part in magpipe_pipeline::recorder::existing_parts(&survey.join("targets")) {
        targets.extend(read_parquet::<GeoTargetFrame>(&part).unwrap().0);
    }
    assert!(!targets.is_empty());
    for t in &targets {
        let north = format!("<td>{:+.2} ± {:.2}</td>", t.position_ned_m[0], t.position_sigma_m[0]);
        let on_map = format!("<td>{:.7}, {:.7}</td>", t.geodetic[0], t.geodetic[1]);
        assert!(survey_page.contains(&north) && survey_page.contains(&on_map), "target {} not in the table", t.seq);
    }
    // Table 2: the passport composed with the pre-calibration gives the
    // twin's true offsets (a rotation the scalar sweep cannot see leaves K's
    // off-diagonal terms apart, docs/method.md §4).
    let scenario: toml::Table =
        toml::from_str(&std::fs::read_to_string(repo("examples/scenarios/paper-bench.toml")).unwrap()).unwrap();
    let truth: Vec<f64> = scenario["truth"]["sensor"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|s| s["offset_nt"].as_array().unwrap().iter().map(|v| v.as_float().unwrap()))
        .collect();
    let shown: Vec<f64> = ["ΔX", "ΔY", "ΔZ"]
        .iter()
        .flat_map(|row| {
            let cell = format!("<td class=\"l\">{row}</td><td>");
            let values: Vec<f64> = bench_page
                .split(cell.as_str())
                .skip(1)
                .map(|rest| {
                    let after = rest.split("</td><td>").nth(1).expect("two columns");
                    after.split(" nT").next().unwrap().parse::<f64>().expect("a number")
                })
                .collect();
            values
        })
        .collect();
    assert_eq!(shown.len(), 12, "three offsets of four sensors");
    // Row-major per axis in `shown`, sensor-major in `truth`.
    for (i, v) in shown.iter().enumerate() {
        let (axis, sensor) = (i / 4, i % 4);
        let t = truth[3 * sensor + axis];
        assert!((v - t).abs() < 0.15, "sensor {} axis {axis}: {v} nT against the true {t} nT", sensor + 1);
    }
    // In the browser: each page loads without a console message, each
    // figure has data drawn in it.
    let profile = dir.path().join("chromium-profile");
    let shots = dir.path().join("shots");
    std::fs::create_dir_all(&shots).unwrap();
    // The survey's maps come first, the time series below them.
    let maps = survey_page.find("<h3>Maps</h3>").expect("the survey page has its maps");
    assert!(maps < survey_page.find("Normalised source strength along the track").unwrap());
    for (name, run, page, expected) in [("bench", &bench, &bench_page, 20), ("survey", &survey, &survey_page, 7)] {
        let (_, log) = screenshot(&run.join("report.html"), (1280, 2000), &profile);
        let console: Vec<&str> = log.lines().filter(|l| l.contains("CONSOLE")).collect();
        assert!(console.is_empty(), "{name}: the page logged {console:?}");
        let figs = figures(page, &shots, name);
        assert_eq!(figs.len(), expected, "{name}'s figures");
        for (i, f) in figs.iter().enumerate() {
            let map = name == "survey" && i < 2;
            let (png, _) = screenshot(f, if map { (640, 640) } else { (560, 320) }, &profile);
            let drawn = coloured_pixels(png);
            eprintln!("{}: {drawn} data pixels", f.display());
            // Measured: 296 (13 stops) to 55 000 per figure; a map is
            // colour wherever the survey was (measured: MAP_PIXELS).
            let least = if map { MAP_PIXELS * 4 / 5 } else { 200 };
            assert!(drawn > least, "{}: only {drawn} data pixels", f.display());
        }
    }
    // The check can fail: a figure with three empty series (axes, grid and
    // a legend of coloured marks) stays under it.
    use magpipe_report::plot::{self, Axes, PALETTE, Range, Series};
    let empty = plot::xy(
        &Axes { title: "empty", x: "x", y: "y" },
        &(0..3).map(|i| Series::dots(format!("s{i}"), PALETTE[i], Vec::new())).collect::<Vec<_>>(),
        Range::Fixed(0.0, 1.0),
        Range::Fixed(0.0, 1.0),
    )
    .unwrap();
    let page = shots.join("empty.html");
    std::fs::write(&page, format!("<!DOCTYPE html><html><body style=\"margin:0\">{empty}</body></html>")).unwrap();
    let drawn = coloured_pixels(screenshot(&page, (560, 320), &profile).0);
    assert!(drawn < 200, "an empty figure has {drawn} data pixels");
    eprintln!("empty figure: {drawn} data pixels");
}
