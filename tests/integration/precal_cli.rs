//! `magpipe precal` and `magpipe convert --map/--scale` as a user with one
//! sensor and a sweep runs them: a CSV of only what the sensor measured, a
//! real sweep recorded in gauss, a sweep that turned about one axis.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_schemas::calibration::{Calibration, PRECAL_PARAMS};
use nalgebra::{Rotation3, Vector3};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

fn magpipe(args: &[&str], dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_magpipe")).args(args).current_dir(dir).output().expect("magpipe runs")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn ok(out: &Output) -> String {
    assert!(out.status.success(), "failed:\n{}\n{}", text(&out.stdout), text(&out.stderr));
    text(&out.stdout)
}

fn hmc(file: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("stages/precal/tests/data/hmc5883l").join(file)
}

const TO_NT: [&str; 3] = ["x_gauss=s1_x_nt", "y_gauss=s1_y_nt", "z_gauss=s1_z_nt"];

#[test]
fn a_one_sensor_csv_without_flags_precalibrates_from_the_command_line() {
    let dir = tempfile::tempdir().expect("tempdir");
    // A tumble through every orientation in a 50 000 nT field, passport
    // errors of hundreds of nT and per cent, 200 nT of white noise.
    let truth = TriangularCorrection { x: [400.0, -250.0, 150.0, 0.03, -0.02, 0.01, 0.004, -0.006, 0.003] };
    let inv = truth.matrix().try_inverse().expect("invertible");
    let field = Vector3::new(20_000.0, 1_000.0, 45_000.0).normalize() * 50_000.0;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let normal = Normal::new(0.0, 200.0).expect("normal");
    let mut csv = String::from("t_s,s1_x_nt,s1_y_nt,s1_z_nt\n");
    for k in 0..4000 {
        let s = std::f64::consts::TAU * k as f64 / 4000.0;
        let r = Rotation3::from_euler_angles(3.0 * s, std::f64::consts::FRAC_PI_2 * (5.3 * s).sin(), 2.1 * s);
        let noise = Vector3::from_fn(|_, _| normal.sample(&mut rng));
        let z = inv * (r.inverse() * field + truth.offset_nt()) + noise;
        csv.push_str(&format!("{},{},{},{}\n", k as f64 * 0.01, z.x, z.y, z.z));
    }
    std::fs::write(dir.path().join("one.csv"), csv).expect("write");
    let out = magpipe(&["precal", "one.csv", "--reference", "50000", "--out", "precal.toml"], dir.path());
    let printed = ok(&out);
    let log = text(&out.stderr);
    assert!(log.contains("`flags` = 0") && log.contains("`s2_x_nt` = NaN (missing)"), "{log}");
    assert!(log.contains("every row is taken as the sweep"), "{log}");
    for p in PRECAL_PARAMS {
        assert!(printed.contains(p), "{p}: {printed}");
    }
    assert!(printed.contains("before") && printed.contains("s2: not calibrated: no readings"), "{printed}");
    let cal = Calibration::load(&dir.path().join("precal.toml")).expect("a calibration file");
    assert_eq!(cal.sensors.len(), 1);
    let p = &cal.sensor("s1").and_then(|s| s.precal.as_ref()).expect("s1's pre-calibration").params;
    for (j, name) in PRECAL_PARAMS.iter().enumerate() {
        let (v, sigma) = (p[*name].value, p[*name].sigma.expect("σ"));
        assert!((v - truth.x[j]).abs() < 4.5 * sigma, "{name}: {v} ± {sigma}, truth {}", truth.x[j]);
        let scale = if j < 3 { 1.0 } else { 1.0 / 50_000.0 };
        assert!(sigma < 20.0 * scale && sigma > 0.5 * scale, "{name}: σ {sigma}");
    }
}

#[test]
fn a_real_sweep_in_gauss_converts_and_precalibrates_and_unit_mistakes_are_named() {
    let dir = tempfile::tempdir().expect("tempdir");
    let src = hmc("full-sphere.csv");
    let src = src.to_str().expect("utf-8 path");
    // As recorded (x_gauss, …): refused, naming the columns and the fix.
    let e = text(&magpipe(&["precal", src, "--reference", "50000", "--out", "p.toml"], dir.path()).stderr);
    assert!(e.contains("x_gauss") && e.contains("magpipe convert IN OUT --map"), "{e}");
    let map = TO_NT.join(",");
    ok(&magpipe(&["convert", src, "sweep.csv", "--map", &map, "--scale", "gauss"], dir.path()));
    let printed = ok(&magpipe(&["precal", "sweep.csv", "--reference", "50000", "--out", "p.toml"], dir.path()));
    assert!(printed.contains("over 8190 usable samples") && printed.contains("0 spikes"), "{printed}");
    assert!(Calibration::load(&dir.path().join("p.toml")).is_ok());
    // Renamed but left in gauss; and a reference in gauss against nT readings.
    ok(&magpipe(&["convert", src, "gauss.csv", "--map", &map], dir.path()));
    let out = magpipe(&["precal", "gauss.csv", "--reference", "50000", "--out", "g.toml"], dir.path());
    assert!(
        !out.status.success() && text(&out.stderr).contains("the readings look like gauss"),
        "{}",
        text(&out.stderr)
    );
    let out = magpipe(&["precal", "sweep.csv", "--reference", "0.5", "--out", "g.toml"], dir.path());
    assert!(
        !out.status.success() && text(&out.stderr).contains("the reference looks like gauss"),
        "{}",
        text(&out.stderr)
    );
    assert!(!dir.path().join("g.toml").exists(), "nothing written for a refused sweep");
}

#[test]
fn a_real_turn_about_one_axis_is_refused_from_the_command_line() {
    let dir = tempfile::tempdir().expect("tempdir");
    let src = hmc("rotate-about-z.csv");
    let map = TO_NT.join(",");
    ok(&magpipe(&["convert", src.to_str().expect("utf-8"), "z.csv", "--map", &map, "--scale", "gauss"], dir.path()));
    for noise in ["1", "300", "10000"] {
        let out =
            magpipe(&["precal", "z.csv", "--reference", "50000", "--noise-nt", noise, "--out", "z.toml"], dir.path());
        let e = text(&out.stderr);
        assert!(!out.status.success() && e.contains("about its z axis") && e.contains("Also tilt it"), "{e}");
    }
    assert!(!dir.path().join("z.toml").exists());
}

#[test]
fn convert_names_what_it_cannot_map() {
    let dir = tempfile::tempdir().expect("tempdir");
    let src = hmc("full-sphere.csv");
    let src = src.to_str().expect("utf-8");
    let e = text(&magpipe(&["convert", src, "o.csv", "--map", "mx=s1_x_nt"], dir.path()).stderr);
    assert!(e.contains("no column `mx` to rename") && e.contains("t_s,x_gauss,y_gauss,z_gauss"), "{e}");
    let e =
        text(&magpipe(&["convert", src, "o.csv", "--map", &TO_NT.join(","), "--scale", "furlongs"], dir.path()).stderr);
    assert!(e.contains("--scale `furlongs`"), "{e}");
    // Two axes of a sensor and not the third is a mapping mistake.
    std::fs::write(dir.path().join("two.csv"), "t_s,s1_x_nt,s1_y_nt\n0,1,2\n").expect("write");
    let e = text(&magpipe(&["precal", "two.csv", "--reference", "50000", "--out", "t.toml"], dir.path()).stderr);
    assert!(e.contains("sensor 1 has some of its axes but not s1_z_nt"), "{e}");
}

/// A real sweep as a raw-frame Parquet file of phase `precal`, sensor 1 only.
fn sweep_parquet(dir: &Path, file: &str) -> Vec<magpipe_schemas::RawFrame> {
    use magpipe_schemas::io::csv::{Mapping, Scaled, read_csv_mapped};
    use magpipe_schemas::io::{Absent, parquet};
    use magpipe_schemas::{FileMeta, Phase, RawFrame};
    let mapping = Mapping {
        rename: TO_NT.iter().map(|m| m.split_once('=').expect("a pair")).map(|(a, b)| (a.into(), b.into())).collect(),
        scale: vec![(Scaled::Fields, 1e5)],
    };
    let (mut frames, _) = read_csv_mapped::<RawFrame>(&hmc(file), &mapping, Absent::Default).expect("the sweep reads");
    frames.iter_mut().for_each(|f| f.set_phase(Phase::Precal));
    parquet::write_parquet(&dir.join("sweep.parquet"), &frames, &FileMeta::new("tmg-paper")).expect("write");
    frames
}

/// A pipeline: `sweep.parquet` replayed into a `precal` of sensor s1, both
/// its streams recorded.
fn one_sensor_pipeline(dir: &Path) {
    let instrument = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/scenarios/paper-instrument.toml");
    let pipeline = format!(
        "[pipeline]\nname = \"one\"\nrecord = [\"precalibrated\", \"precal\"]\n\n\
         [[stage]]\nname = \"replay\"\nkind = \"replay\"\noutputs = [\"raw\"]\nparams = {{ file = \"sweep.parquet\" }}\n\n\
         [[stage]]\nname = \"precal\"\nkind = \"precal\"\ninputs = [\"raw\"]\noutputs = [\"precalibrated\", \"precal\"]\n\
         params = {{ instrument = \"{}\", reference = 50000, sensors = [\"s1\"] }}\n",
        instrument.display()
    );
    std::fs::write(dir.join("one.toml"), pipeline).expect("write");
}

#[test]
fn the_precal_kind_calibrates_the_one_sensor_a_live_stream_has() {
    use magpipe_schemas::PrecalibratedFrame;
    use magpipe_schemas::io::parquet;
    let dir = tempfile::tempdir().expect("tempdir");
    let frames = sweep_parquet(dir.path(), "full-sphere.csv");
    one_sensor_pipeline(dir.path());
    ok(&magpipe(&["run", "one.toml", "--out", "run"], dir.path()));
    let parts = |stream: &str| magpipe_pipeline::recorder::existing_parts(&dir.path().join("run").join(stream));
    let mut solution = Vec::new();
    for p in parts("precal") {
        solution.extend(parquet::read_parquet::<magpipe_schemas::solution::PrecalRow>(&p).expect("rows").0);
    }
    assert_eq!(solution.len(), 1, "one row, for s1");
    assert_eq!((solution[0].seq, solution[0].sensor.as_str()), (0, "s1"));
    let mut c: Vec<PrecalibratedFrame> = Vec::new();
    for p in parts("precalibrated") {
        c.extend(parquet::read_parquet::<PrecalibratedFrame>(&p).expect("frames").0);
    }
    assert_eq!(c.len(), frames.len());
    // The exact fit's spread on this sweep is 0.4603 % (stages/precal/tests/precal/real_sweep.rs).
    let n: Vec<f64> = c.iter().map(|f| Vector3::from(f.c_nt[0]).norm()).collect();
    let mean = n.iter().sum::<f64>() / n.len() as f64;
    let spread = (n.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n.len() as f64).sqrt() / mean;
    assert!((spread / 0.004603 - 1.0).abs() < 0.01, "spread {spread}");
    assert!(c.iter().all(|f| f.c_nt[1..].iter().flatten().all(|v| v.is_nan())), "the other sensors stay NaN");
}

#[test]
fn a_live_sweep_about_one_axis_stops_the_run_once_without_restarts() {
    let dir = tempfile::tempdir().expect("tempdir");
    sweep_parquet(dir.path(), "rotate-about-z.csv");
    one_sensor_pipeline(dir.path());
    let out = magpipe(&["run", "one.toml", "--out", "run"], dir.path());
    let log = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{log}");
    assert_eq!(log.matches("about its z axis").count(), 1, "the refusal, once: {log}");
    assert!(!log.contains("restarting"), "a refused sweep is not restarted: {log}");
}
