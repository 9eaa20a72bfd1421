//! The twin against independent truth: the true calibration (read back from
//! the written `truth.toml`) applied to the raw data leaves exactly the
//! configured noise, and the bench source field recomputed from the truth
//! file's geometry with the physics crate explains the bench data.

use std::path::{Path, PathBuf};

use magpipe_physics::dipole;
use magpipe_physics::rotation;
use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_schemas::calibration::{Calibration, PRECAL_PARAMS};
use magpipe_schemas::frame::flags;
use magpipe_schemas::io::parquet::read_parquet;
use magpipe_schemas::{Phase, RawFrame, TruthFrame};
use magpipe_twin::scenario::{Coverage, FaultSpec};
use magpipe_twin::session::{WriteOptions, write_session};
use magpipe_twin::{Scenario, Twin};
use nalgebra::Vector3;

fn scenario_path(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/scenarios").join(name)
}

struct Session {
    raw: Vec<RawFrame>,
    truth: Vec<TruthFrame>,
    cal: Calibration,
    _dir: tempfile::TempDir,
}

fn simulate(twin: &Twin) -> Session {
    let dir = tempfile::tempdir().unwrap();
    let summary = write_session(twin, dir.path(), WriteOptions::default(), |_| {}).unwrap();
    let (raw, _) = read_parquet::<RawFrame>(&dir.path().join("raw.parquet")).unwrap();
    let (truth, _) = read_parquet::<TruthFrame>(&dir.path().join("truth_frames.parquet")).unwrap();
    assert_eq!(raw.len() as u64, summary.frames);
    let cal = Calibration::load(&dir.path().join("truth.toml")).unwrap();
    // The session's copy stands alone, also of a file on a base (harsh's).
    let inst = magpipe_schemas::instrument::Instrument::load(&dir.path().join("instrument.toml")).unwrap();
    assert_eq!(inst, twin.loaded.instrument, "the session's instrument file");
    Session { raw, truth, cal, _dir: dir }
}

fn true_precal(cal: &Calibration, k: usize) -> TriangularCorrection {
    let p = &cal.sensors[k].precal.as_ref().expect("truth has precal").params;
    TriangularCorrection { x: PRECAL_PARAMS.map(|n| p[n].value) }
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

#[test]
fn true_calibration_leaves_the_configured_noise() {
    let loaded = Scenario::load(&scenario_path("paper-bench.toml")).unwrap();
    let sigma = loaded.instrument.noise.fluxgate_nt;
    let sigma_s = loaded.instrument.noise.scalar_nt;
    let s = simulate(&Twin::new(loaded).unwrap());
    let corr: Vec<_> = (0..4).map(|k| true_precal(&s.cal, k)).collect();
    let (mut vs_truth, mut vs_scalar, mut passport) = (Vec::new(), Vec::new(), Vec::new());
    for (r, t) in s.raw.iter().zip(&s.truth) {
        assert_eq!(r.seq, t.seq);
        if r.phase() != Some(Phase::Precal) {
            continue;
        }
        for (k, corr) in corr.iter().enumerate() {
            let z = Vector3::from(r.b_nt[k]);
            let c = corr.apply(&z);
            vs_truth.push(c.norm() - Vector3::from(t.b_true_nt[k]).norm());
            vs_scalar.push(c.norm() - r.scalar_nt);
            passport.push(z.norm() - r.scalar_nt);
        }
    }
    assert!(vs_truth.len() >= 100_000, "{} samples", vs_truth.len());
    let ratio = rms(&vs_truth) / sigma;
    eprintln!(
        "precal: {} magnitude residuals, RMS/noise = {ratio:.4}; passport RMS {:.0} nT",
        vs_truth.len(),
        rms(&passport)
    );
    assert!((0.95..=1.05).contains(&ratio), "magnitude residual / noise = {ratio}");
    // Against the scalar sensor the scalar's own noise adds in quadrature.
    let ratio_s = rms(&vs_scalar) / (sigma * sigma + sigma_s * sigma_s).sqrt();
    assert!((0.95..=1.05).contains(&ratio_s), "vs scalar: {ratio_s}");
    // The passport conversion alone is off by of order 1000 nT (docs/method.md §7).
    let p = rms(&passport);
    assert!((200.0..3000.0).contains(&p), "passport residual {p} nT");
}

#[test]
fn bench_data_minus_the_true_source_field_leave_only_noise() {
    let loaded = Scenario::load(&scenario_path("paper-bench.toml")).unwrap();
    let sigma = loaded.instrument.noise.fluxgate_nt;
    let base = loaded.instrument.base_index();
    let s = simulate(&Twin::new(loaded).unwrap());
    let bench = s.cal.bench.as_ref().expect("truth has the bench");
    let j = |n: &str| bench.joint[n].value;
    let dir = Vector3::from(magpipe_schemas::instrument::direction_ned(
        j("dipole_declination_rad").to_degrees(),
        j("dipole_inclination_rad").to_degrees(),
    ));
    // Base sensor's calibrated axes in the turntable frame, from the truth file.
    let r_t_cal = rotation::from_heading_pitch_roll(j("azimuth_zero_rad"), j("base_tilt_y_rad"), j("base_tilt_x_rad"));
    let corr = true_precal(&s.cal, base);

    let (mut residual, mut stop_res) = (Vec::new(), Vec::new());
    let mut stop = 0usize;
    let mut last_az = f64::NAN;
    let flush = |stop_res: &mut Vec<Vector3<f64>>, residual: &mut Vec<f64>| {
        if stop_res.is_empty() {
            return;
        }
        // Remove the stop's constant Earth field; what is left must be noise.
        let mean = stop_res.iter().sum::<Vector3<f64>>() / stop_res.len() as f64;
        residual.extend(stop_res.iter().flat_map(|v| (v - mean).iter().copied().collect::<Vec<_>>()));
        stop_res.clear();
    };
    for (r, t) in s.raw.iter().zip(&s.truth) {
        if r.phase() != Some(Phase::Bench) {
            continue;
        }
        if r.azimuth_deg != last_az {
            flush(&mut stop_res, &mut residual);
            if !last_az.is_nan() {
                stop += 1;
            }
            last_az = r.azimuth_deg;
        }
        let az = &bench.azimuths[stop];
        assert_eq!(az.azimuth_deg, r.azimuth_deg);
        // The true turntable angle (the encoder shows the commanded one).
        let r_lab_cal = rotation::from_heading_pitch_roll(t.azimuth_true_deg.to_radians(), 0.0, 0.0) * r_t_cal;
        let b_src_lab = dipole::field_nt(&Vector3::from(az.position_m), &(dir * t.moment_true_am2));
        let b_src = r_lab_cal.inverse() * b_src_lab;
        assert!(
            (b_src - Vector3::from(t.b_source_nt[base])).norm() < 1e-6 * (1.0 + b_src.norm()),
            "stop {stop}: {b_src} vs {:?}",
            t.b_source_nt[base]
        );
        stop_res.push(corr.apply(&Vector3::from(r.b_nt[base])) - b_src);
    }
    flush(&mut stop_res, &mut residual);
    assert_eq!(stop + 1, bench.azimuths.len(), "a full turn and back: 13 stops");
    let ratio = rms(&residual) / sigma;
    eprintln!("bench: {} residual components, RMS/noise = {ratio:.4}", residual.len());
    assert!((0.95..=1.05).contains(&ratio), "bench residual / noise = {ratio} over {} samples", residual.len());
}

#[test]
fn same_seed_same_data_other_seed_other_noise() {
    let a = Twin::new(Scenario::load(&scenario_path("paper-bench.toml")).unwrap()).unwrap();
    let mut loaded = Scenario::load(&scenario_path("paper-bench.toml")).unwrap();
    let b = Twin::new(loaded.clone()).unwrap();
    loaded.scenario.seed += 1;
    let c = Twin::new(loaded).unwrap();
    let first = |t: &Twin| {
        let mut out = Vec::new();
        t.generate(1000, |r: &[RawFrame], _: &[TruthFrame]| -> Result<(), ()> {
            if out.is_empty() {
                out.extend_from_slice(r);
            }
            Ok(())
        })
        .unwrap();
        out
    };
    // Debug text, so NaN (azimuth off the bench) compares equal to itself.
    let text = |t: &Twin| format!("{:?}", first(t));
    assert!(text(&a) == text(&b), "same seed, different data");
    assert!(text(&a) != text(&c), "other seed, same data");
}

#[test]
fn harsh_scenario_has_wmm_field_faults_and_two_axis_coverage() {
    let loaded = Scenario::load(&scenario_path("paper-bench-harsh.toml")).unwrap();
    let precal = loaded.scenario.precal.clone().unwrap();
    assert_eq!(precal.coverage, Coverage::TwoAxis);
    let twin = Twin::new(loaded).unwrap();
    assert_eq!(twin.precal_attitudes.len(), 12 * 5);
    let s = simulate(&twin);
    let dropouts = s.raw.iter().filter(|f| f.flags & flags::dropout(0) != 0).count();
    let n = s.raw.len() as f64;
    // Rate 1e-3 per frame and sensor: the count is Poisson.
    let expect = 1e-3 * n;
    assert!((dropouts as f64 - expect).abs() < 5.0 * expect.sqrt() + 1.0, "{dropouts} vs {expect}");
    assert!(
        s.raw
            .iter()
            .filter(|f| f.flags & flags::dropout(0) != 0)
            .all(|f| f.b_nt[0].iter().all(|v| v.is_nan()) && !f.sensor_ok(0))
    );
    assert!(s.raw.iter().any(|f| f.flags & flags::SCALAR_DROPOUT != 0 && f.scalar_nt.is_nan()));
    // WMM at 55.75° N: a steep downward field of about 52 µT.
    let e = Vector3::from(s.truth[0].earth_ned_nt);
    assert!((45_000.0..58_000.0).contains(&e.norm()) && e.z > 2.0 * e.x, "{e}");
    // The bench's true angles differ from the encoder by the 0.15° setting error.
    let errs: Vec<f64> = s
        .raw
        .iter()
        .zip(&s.truth)
        .filter(|(r, _)| r.phase() == Some(Phase::Bench))
        .map(|(r, t)| (t.azimuth_true_deg - r.azimuth_deg + 180.0).rem_euclid(360.0) - 180.0)
        .collect();
    let e_rms = rms(&errs);
    assert!((0.05..0.4).contains(&e_rms), "setting error RMS {e_rms}°");
}

#[test]
fn saturation_clips_and_flags() {
    let mut loaded = Scenario::load(&scenario_path("paper-bench.toml")).unwrap();
    for s in &mut loaded.instrument.sensors {
        s.range_nt = 40_000.0;
    }
    loaded.scenario.faults = FaultSpec::default();
    let twin = Twin::new(loaded).unwrap();
    let mut saturated = 0usize;
    twin.generate(4096, |raw: &[RawFrame], _: &[TruthFrame]| -> Result<(), ()> {
        for f in raw {
            for k in 0..4 {
                let clipped = f.b_nt[k].iter().any(|v| v.abs() >= 40_000.0);
                assert_eq!(clipped, f.flags & flags::saturated(k) != 0, "seq {}", f.seq);
                assert!(f.b_nt[k].iter().all(|v| v.abs() <= 40_000.0));
                saturated += usize::from(clipped);
            }
        }
        Ok(())
    })
    .unwrap();
    assert!(saturated > 1000, "a 48 µT vertical field must saturate a 40 µT range: {saturated}");
}

#[test]
fn survey_moves_along_lines_at_the_set_speed() {
    let loaded = Scenario::load(&scenario_path("paper-bench.toml")).unwrap();
    let spec = loaded.scenario.survey.clone().unwrap();
    let rate = loaded.scenario.rate_hz;
    let s = simulate(&Twin::new(loaded).unwrap());
    let survey: Vec<&TruthFrame> = s.truth.iter().filter(|t| t.phase == Phase::Survey as u8).collect();
    let per_line = (spec.line_length_m / spec.speed_m_s * rate).round() as usize;
    assert_eq!(survey.len(), per_line * spec.lines);
    let p0 = Vector3::from(survey[0].position_ned_m);
    let p1 = Vector3::from(survey[1].position_ned_m);
    assert!(((p1 - p0).norm() * rate - spec.speed_m_s).abs() < 1e-9);
    assert!((p0 - Vector3::from(spec.origin_ned_m)).norm() < 1e-12);
    // Height is −z and constant.
    assert!(survey.iter().all(|t| (t.position_ned_m[2] - spec.origin_ned_m[2]).abs() < 1e-12));
    // The target's field is there: strongest near the target, a few tens of nT.
    let peak = survey.iter().map(|t| Vector3::from(t.b_source_nt[0]).norm()).fold(0.0, f64::max);
    assert!((5.0..500.0).contains(&peak), "peak target field {peak} nT");
}

#[test]
fn bad_scenarios_are_refused_with_the_field_named() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(scenario_path("paper-bench.toml")).unwrap();
    std::fs::copy(scenario_path("paper-instrument.toml"), dir.path().join("paper-instrument.toml")).unwrap();
    let check = |from: &str, to: &str, want: &str| {
        let p = dir.path().join("s.toml");
        std::fs::write(&p, text.replace(from, to)).unwrap();
        let e = Scenario::load(&p).unwrap_err().to_string();
        assert!(e.contains(want) && e.contains("s.toml"), "{e}");
    };
    check("id = \"s4\"\noffset_nt", "id = \"s9\"\noffset_nt", "no true errors for sensor `s4`");
    check("source = \"dc\"", "source = \"ac\"", "ac_frequency_hz");
    check("rate_hz = 100.0", "rate_hz = 0.0", "rate_hz");
    check("azimuth_step_deg = 30.0", "azimuth_step_deg = -30.0", "azimuth_step_deg");
    check("instrument = \"paper-instrument.toml\"", "instrument = \"missing.toml\"", "missing.toml");
}

#[test]
fn ac_source_records_a_sinusoidal_moment_with_the_measurement_bias() {
    let mut loaded = Scenario::load(&scenario_path("paper-bench.toml")).unwrap();
    let rate = loaded.scenario.rate_hz;
    let b = loaded.scenario.bench.as_mut().unwrap();
    b.source = magpipe_twin::scenario::SourceMode::Ac;
    b.ac_frequency_hz = Some(5.0);
    b.moment_scale_error_rel = 0.01;
    loaded.scenario.precal = None;
    loaded.scenario.survey = None;
    let twin = Twin::new(loaded).unwrap();
    let bias = twin.bench.as_ref().unwrap().moment_bias_rel;
    assert!(bias != 0.0 && bias.abs() < 0.05, "{bias}");
    let mut n = 0;
    twin.generate(4096, |raw: &[RawFrame], truth: &[TruthFrame]| -> Result<(), ()> {
        for (r, t) in raw.iter().zip(truth) {
            // Within a stop the moment is M sin(2π f t) since the stop started.
            let want = 100.0 * (2.0 * std::f64::consts::PI * 5.0 * ((r.seq % 2000) as f64 / rate)).sin();
            assert!((t.moment_true_am2 - want).abs() < 1e-9, "seq {}", r.seq);
            assert!((r.moment_am2 - want * (1.0 + bias)).abs() < 1e-9);
            n += 1;
        }
        Ok(())
    })
    .unwrap();
    assert_eq!(n, 13 * 2000);
}
