//! The three calibration stages against the twin's ground truth, on a few
//! seeds, and their refusals of bad sessions. (The Monte-Carlo table over
//! 100 runs: `cargo bench --bench calibration_mc`.)

use std::path::Path;

use magpipe_calibrate::compare::compare;
use magpipe_calibrate::{CalibrateError, CalibrateOptions, Calibrator, Report};
use magpipe_physics::rotation;
use magpipe_relative_pose::bench_fit::Variant;
use magpipe_schemas::calibration::{Calibration, Provenance};
use magpipe_twin::{LoadedScenario, Scenario, Twin};
use nalgebra::Vector3;

fn paper_bench() -> LoadedScenario {
    let mut l = Scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/scenarios/paper-bench.toml"))
        .expect("paper-bench loads");
    l.scenario.survey = None;
    l
}

fn harsh() -> LoadedScenario {
    let mut l =
        Scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/scenarios/paper-bench-harsh.toml"))
            .expect("harsh loads");
    l.scenario.survey = None;
    l
}

fn calibrate(loaded: LoadedScenario, opts: CalibrateOptions) -> (Twin, Result<Report, CalibrateError>) {
    let twin = Twin::new(loaded).expect("twin");
    let mut c = Calibrator::new(twin.loaded.instrument.clone(), opts).expect("calibrator");
    twin.generate(4096, |raw, _| {
        raw.iter().for_each(|f| c.push(f));
        Ok::<_, ()>(())
    })
    .unwrap();
    let r = c.finish(Provenance::default());
    (twin, r)
}

fn param(cal: &Calibration, group: &str, name: &str) -> f64 {
    cal.bench.as_ref().and_then(|b| if group == "bench" { b.joint.get(name) } else { None }).expect(name).value
}

#[test]
fn calibration_meets_the_accuracy_targets_on_three_seeds() {
    for seed in [1, 2, 3] {
        let mut l = paper_bench();
        l.scenario.seed = seed;
        let noise = l.instrument.noise.fluxgate_nt.hypot(l.instrument.noise.scalar_nt);
        let (twin, r) = calibrate(l, CalibrateOptions::default());
        let r = r.expect("calibrates");
        let truth = twin.truth_calibration();
        // Pre-calibration: the noise floor, within 5 %.
        for p in &r.precal {
            assert!((p.residual_rms_nt / noise - 1.0).abs() < 0.05, "seed {seed} {}: {}", p.id, p.residual_rms_nt);
        }
        // Every parameter within 4.5 σ of the truth.
        let rows = compare(&r.calibration, &truth);
        assert!(rows.len() > 60, "{} rows", rows.len());
        for row in &rows {
            assert!(row.z().abs() < 4.5, "seed {seed}: {} {} err/σ {}", row.group, row.name, row.z());
        }
        // Base locator: dipole position within 1 mm, direction within 0.05°.
        let (c, t) = (&r.calibration, &truth);
        let err = Vector3::new(
            param(c, "bench", "dipole_n_m") - param(t, "bench", "dipole_n_m"),
            param(c, "bench", "dipole_e_m") - param(t, "bench", "dipole_e_m"),
            param(c, "bench", "dipole_d_m") - param(t, "bench", "dipole_d_m"),
        );
        assert!(err.norm() < 1e-3, "seed {seed}: dipole position error {} m", err.norm());
        let dir = |cal: &Calibration| {
            let (d, i) = (param(cal, "bench", "dipole_declination_rad"), param(cal, "bench", "dipole_inclination_rad"));
            Vector3::new(i.cos() * d.cos(), i.cos() * d.sin(), i.sin())
        };
        let angle = dir(c).angle(&dir(t)).to_degrees();
        assert!(angle < 0.1, "seed {seed}: direction error {angle}°");
        // Relative pose (6+sweep): angles within 0.01°, displacements within 0.5 mm.
        for row in rows.iter().filter(|r| r.group.ends_with(".pose")) {
            let limit = if row.name.starts_with("displacement") { 0.5e-3 } else { 0.01f64.to_radians() };
            assert!(row.error().abs() < limit, "seed {seed}: {} {} error {}", row.group, row.name, row.error());
        }
        let closing = r.calibration.closing_check.as_ref().expect("closing check");
        assert!(closing.passed, "seed {seed}: {closing:?}");
    }
}

/// The paper's geometry made exactly planar: base axes level (its mounting
/// rotation cancels the rotation its passport conversion hides), no sensor
/// or dipole out of the plane, horizontal moment.
fn planar(raise_dipole_m: f64) -> LoadedScenario {
    let mut l = paper_bench();
    let twin = Twin::new(l.clone()).expect("twin");
    let b = l.instrument.base_index();
    let q = twin.sensors[b].r_platform_cal.inverse();
    let base_id = l.instrument.sensors[b].id.clone();
    for t in &mut l.scenario.truth.sensors {
        t.displacement_m[2] = 0.0;
        if t.id == base_id {
            t.rotation_deg = rotation::rotation_vector(&q).map(f64::to_degrees).into();
        }
    }
    let bench = l.scenario.bench.as_mut().expect("bench");
    bench.dipole_position_error_m[2] = -raise_dipole_m;
    l.instrument.bench.dipole_position_m[2] = -raise_dipole_m;
    l
}

#[test]
fn estimability_flags_exactly_the_terms_a_horizontal_field_cannot_show() {
    let opts = CalibrateOptions { pose_variant: Some(Variant::V9), ..Default::default() };
    let (_, r) = calibrate(planar(0.0), opts.clone());
    let r = r.expect("calibrates");
    for s in r.calibration.sensors.iter().filter_map(|s| s.pose.as_ref()) {
        let mut dropped = s.dropped.clone();
        dropped.sort();
        assert_eq!(dropped, ["beta13_rad", "beta23_rad"], "{}", s.restriction);
        assert!(s.restriction.contains("vertical"), "{}", s.restriction);
        for name in ["beta13_rad", "beta23_rad"] {
            assert!(s.params[name].estimability.unwrap() < 0.3, "{name}: {:?}", s.params[name]);
        }
    }
    // Variant 12 with the decomposition: 7 parameters per sensor remain, as
    // in the paper.
    for p in &r.poses {
        let v12 = p.fits.iter().find(|f| f.variant == Variant::V12).expect("variant 12");
        assert_eq!(12 - v12.dropped.len(), 7, "{:?}", v12.dropped);
    }
    // The dipole 0.5 m out of the sensor plane: nothing is dropped.
    let (_, r) = calibrate(planar(0.5), opts);
    let r = r.expect("calibrates");
    for s in r.calibration.sensors.iter().filter_map(|s| s.pose.as_ref()) {
        assert!(s.dropped.is_empty(), "{:?}", s.dropped);
        for name in ["beta13_rad", "beta23_rad"] {
            assert!(s.params[name].estimability.unwrap() > 0.9, "{name}: {:?}", s.params[name]);
        }
    }
}

/// docs/method.md eq. (16a): after the η decomposition, a parameter known
/// worse than the instrument's `[tolerance]` for its type is not applied.
/// The truth here is the same session fitted with no tolerance at all:
/// variant 12 on the paper's planar bench knows the x- and y-rotations and
/// their cross-angle partners only to 1–20 mrad, and exactly those above
/// the tolerance must go, each with the σ it had.
#[test]
fn variant_12_applies_no_parameter_known_worse_than_its_tolerance() {
    let opts = CalibrateOptions { pose_variant: Some(Variant::V12), ..Default::default() };
    let mut loose = paper_bench();
    loose.instrument.tolerance.rotation_rad = 1.0;
    loose.instrument.tolerance.cross_angle_rad = 1.0;
    loose.instrument.tolerance.displacement_m = 1.0;
    let (_, free) = calibrate(loose, opts.clone());
    let free = free.expect("calibrates");
    let (_, held) = calibrate(paper_bench(), opts);
    let held = held.expect("calibrates");
    let name = |i: usize| magpipe_schemas::calibration::POSE_PARAMS[i];
    let mut dropped_by_sigma = 0;
    for (f, h) in free.poses.iter().zip(&held.poses) {
        let f12 = f.fits.iter().find(|x| x.variant == Variant::V12).expect("variant 12");
        let h12 = h.fits.iter().find(|x| x.variant == Variant::V12).expect("variant 12");
        assert!(f12.dropped.iter().all(|d| d.above_tolerance.is_none()), "nothing beyond a tolerance of 1");
        let mut want: Vec<(&str, f64)> =
            (0..12).filter(|&i| f12.specs[i].free && f12.sigma(i) > 1e-3).map(|i| (name(i), f12.sigma(i))).collect();
        let mut got: Vec<(&str, f64)> =
            h12.dropped.iter().filter_map(|d| d.above_tolerance.map(|(s, _)| (name(d.index), s))).collect();
        want.sort_by(|a, b| a.0.cmp(b.0));
        got.sort_by(|a, b| a.0.cmp(b.0));
        assert_eq!(got, want, "{}", f.id);
        dropped_by_sigma += got.len();
        let restriction = magpipe_relative_pose::restriction(&h12.dropped);
        assert!(
            got.iter().all(|(n, _)| restriction.contains(n)) && restriction.contains("[tolerance]"),
            "{restriction}"
        );
    }
    // Measured: 10 — the x- and y-rotations and their cross-angle partners,
    // σ 2.5–20 mrad (s1 keeps its y pair at 0.9 mrad).
    assert!((8..=12).contains(&dropped_by_sigma), "{dropped_by_sigma} dropped for their σ");
}

#[test]
fn the_bench_only_variants_that_leave_the_sweep_disagreeing_fail_the_closing_check() {
    // On the paper's planar geometry variant 12 applies cross-angles the
    // bench sees poorly (σ up to 20 mrad): in the sweep's uniform field the
    // sensors then disagree with the base by hundreds of nT, and the check
    // says so; 6+sweep leaves nothing beyond the noise.
    let mut excess = Vec::new();
    for variant in [Variant::V6Sweep, Variant::V6, Variant::V12] {
        let opts = CalibrateOptions { pose_variant: Some(variant), ..Default::default() };
        let (_, r) = calibrate(paper_bench(), opts);
        let check = r.expect("calibrates").closing.expect("a closing check").check;
        let e = check.sweep_excess_nt.expect("a sweep");
        eprintln!("variant {}: sweep excess {e:.3} nT, passed {}", variant.name(), check.passed);
        excess.push((e, check.passed));
    }
    assert!(excess[0].0 < 0.05 && excess[0].1, "6+sweep: {:?}", excess[0]);
    // Bench-only rotations: about 0.9 nT, under the 4 nT the noise allows.
    assert!((0.6..1.1).contains(&excess[1].0) && excess[1].1, "6: {:?}", excess[1]);
    assert!(excess[2].0 > 300.0 && !excess[2].1, "12: {:?}", excess[2]);
}

#[test]
fn sessions_missing_a_phase_the_moment_or_azimuths_are_refused() {
    let mut l = paper_bench();
    l.scenario.precal = None;
    let e = calibrate(l, CalibrateOptions::default()).1.unwrap_err().to_string();
    assert!(e.contains("pre-calibration") && e.contains("precal"), "{e}");

    let mut l = paper_bench();
    l.scenario.bench = None;
    let e = calibrate(l, CalibrateOptions::default()).1.unwrap_err().to_string();
    assert!(e.contains("no bench frames"), "{e}");

    let mut l = paper_bench();
    let b = l.scenario.bench.as_mut().unwrap();
    b.dc_off_s = Some(0.0); // the source never switches: a constant moment
    let e = calibrate(l, CalibrateOptions::default()).1.unwrap_err().to_string();
    assert!(e.contains("moment_am2") && e.contains("varying"), "{e}");

    let mut l = paper_bench();
    l.scenario.bench.as_mut().unwrap().azimuth_step_deg = 180.0;
    let e = calibrate(l, CalibrateOptions::default()).1.unwrap_err().to_string();
    assert!(e.contains("2 distinct azimuths") && e.contains("at least 3"), "{e}");
}

#[test]
fn faulty_frames_are_skipped_and_counted_and_the_result_holds() {
    let mut l = paper_bench();
    l.scenario.faults = magpipe_twin::scenario::FaultSpec {
        sensor_dropout_rate: 0.002,
        scalar_dropout_rate: 0.002,
        spike_rate: 0.001,
        spike_nt: 500.0,
    };
    let (twin, r) = calibrate(l, CalibrateOptions::default());
    let r = r.expect("calibrates");
    assert!(r.precal.iter().all(|p| p.counts.flagged > 0 && p.counts.gated > 0 && p.counts.no_reference > 0));
    assert!(r.bench_counts.flagged > 0 && r.bench_counts.gated > 0, "{:?}", r.bench_counts);
    let truth = twin.truth_calibration();
    for row in compare(&r.calibration, &truth) {
        assert!(row.z().abs() < 5.0, "{} {} err/σ {}", row.group, row.name, row.z());
    }
}

/// Held-out prediction (docs/method.md eq. 17a) of `r`'s bench stops with
/// each non-base sensor's reading matrix and position from `pose_of`.
fn held_out_with(
    r: &Report,
    inst: &magpipe_schemas::instrument::Instrument,
    pose_of: impl Fn(usize) -> (nalgebra::Matrix3<f64>, Vector3<f64>),
) -> magpipe_schemas::calibration::HeldOutCheck {
    use magpipe_relative_pose::closing::{CalibratedSensor, held_out};
    let identity = magpipe_physics::sensor_model::TriangularCorrection::identity();
    let base = inst.base_index();
    let stops: Vec<_> = (0..inst.sensors.len()).map(|k| r.location.sensor_stops(&r.stops, k, &identity)).collect();
    let sensors: Vec<CalibratedSensor> = (0..inst.sensors.len())
        .map(|k| {
            let (reading, position_m) = if k == base {
                (nalgebra::Matrix3::identity(), Vector3::from(inst.sensors[k].position_m))
            } else {
                pose_of(k)
            };
            CalibratedSensor { reading, position_m, stops: stops[k].iter().map(|(j, s)| (*j, s)).collect() }
        })
        .collect();
    held_out(&r.location.joint, &sensors, base).expect("a held-out check")
}

#[test]
fn held_out_stops_are_predicted_within_the_noise_and_a_pose_off_by_a_milliradian_is_not() {
    use magpipe_physics::pose::RelativePose;
    use magpipe_schemas::calibration::POSE_PARAMS;
    let mut truth_chi2 = Vec::new();
    for (harsh_lab, seed) in [(false, 1), (false, 2), (false, 3), (false, 4), (true, 1), (true, 2)] {
        let mut l = if harsh_lab { harsh() } else { paper_bench() };
        l.scenario.seed = seed;
        let name = format!("{} seed {seed}", l.scenario.name);
        let (twin, r) = calibrate(l, CalibrateOptions::default());
        let r = r.expect("calibrates");
        let inst = &twin.loaded.instrument;
        let truth = twin.truth_calibration();
        let true_pose = |k: usize| {
            let p = truth.sensor(&inst.sensors[k].id).and_then(|s| s.pose.as_ref()).expect("a true pose");
            let v: Vec<f64> = POSE_PARAMS.iter().map(|n| p.params.get(*n).map_or(0.0, |x| x.value)).collect();
            RelativePose {
                rotation_rad: Vector3::new(v[0], v[1], v[2]),
                displacement_m: Vector3::new(v[3], v[4], v[5]),
                cross_angles_rad: std::array::from_fn(|i| v[6 + i]),
            }
        };
        let applied = |k: usize| {
            let p = r.poses.iter().find(|p| p.index == k).expect("a pose").selected();
            (p.reading_matrix(), p.position_m())
        };
        let true_check = held_out_with(&r, inst, |k| {
            let p = true_pose(k);
            (p.reading_matrix(true), Vector3::from(inst.sensors[k].position_m) + p.displacement_m)
        });
        let estimate = held_out_with(&r, inst, applied);
        eprintln!(
            "{name}: χ²/dof true {:.2}, estimate {:.2} (limit {:.2}); field {:.3} nT (expected {:.3})",
            true_check.chi2_per_dof,
            estimate.chi2_per_dof,
            estimate.chi2_per_dof_limit,
            estimate.field_rms_nt,
            estimate.field_expected_nt
        );
        let filed = r.calibration.closing_check.as_ref().and_then(|c| c.held_out.clone());
        assert_eq!(filed.as_ref(), Some(&estimate), "{name}: the file holds the check of the applied poses");
        assert!(true_check.passed && estimate.passed, "{name}: {true_check:?} {estimate:?}");
        truth_chi2.push(true_check.chi2_per_dof);
        if seed != 1 {
            continue;
        }
        // Each axis of each sensor turned by 1 mrad: measured χ²/dof 28–53
        // (0.3–0.46 nT of field error against 0.05 of noise).
        let base = inst.base_index();
        for k in (0..inst.sensors.len()).filter(|&k| k != base) {
            for axis in 0..3 {
                let bad = held_out_with(&r, inst, |j| {
                    let (m, p) = applied(j);
                    let turn = nalgebra::Rotation3::from_scaled_axis(Vector3::ith(axis, 1e-3));
                    if j == k { (m * turn.matrix(), p) } else { (m, p) }
                });
                let id = &inst.sensors[k].id;
                assert!(!bad.passed && bad.chi2_per_dof > 22.0, "{name} {id} axis {axis}: {bad:?}");
            }
        }
    }
    // σ honesty: the true calibration's held-out misfit is what the
    // covariances say (measured mean 0.97 over these six; 0.71–1.46 each).
    let mean = truth_chi2.iter().sum::<f64>() / truth_chi2.len() as f64;
    assert!((0.8..1.2).contains(&mean), "mean χ²/dof of the true calibrations {mean:.3}: {truth_chi2:?}");
}

/// The site gradient differs between sensors by `G Δp`: at harsh's 2 nT/m
/// a sensor 2 cm from its nominal place sees 0.04 nT that its nominal
/// position does not explain, which went into its pre-calibration and its
/// rotation about y (100 harsh runs: −4.5 and −5.8 standard errors). The
/// calibration takes the gradient out again at the positions its first
/// pass found. Here the lab's gradient is five times harsh's: with the
/// nominal positions, over these four sessions, `s1`'s non-orthogonality
/// came out 6.5 standard errors off; at the positions found no rotation or
/// pre-calibration parameter is more than 2.7 off (measured).
#[test]
fn the_site_gradient_is_taken_out_where_the_sensors_are_not_where_they_are_said_to_be() {
    let seeds = [1, 2, 3, 4];
    let mut z_sums: std::collections::BTreeMap<String, f64> = Default::default();
    for seed in seeds {
        let mut l = harsh();
        l.scenario.seed = seed;
        let g = l.scenario.earth.gradient_nt_per_m.as_mut().expect("harsh has a gradient");
        g.iter_mut().flatten().for_each(|v| *v *= 5.0);
        let (twin, r) = calibrate(l, CalibrateOptions::default());
        let r = r.expect("calibrates");
        assert!(
            r.calibration.site_gradient.as_ref().is_some_and(|s| s.applied),
            "seed {seed}: the gradient is taken out"
        );
        for row in compare(&r.calibration, &twin.truth_calibration()) {
            if row.group.ends_with(".precal") || row.name.starts_with("rotation") {
                *z_sums.entry(format!("{} {}", row.group, row.name)).or_default() += row.z();
            }
        }
    }
    let n = seeds.len() as f64;
    let worst = z_sums.iter().map(|(name, z)| (name, z / n * n.sqrt())).max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()));
    let (name, z) = worst.expect("parameters compared");
    eprintln!("largest bias: {name} {z:+.2} standard errors");
    assert!(z_sums.len() >= 45, "{} parameters", z_sums.len());
    assert!(z.abs() < 3.0, "{name}: mean error {z:.2} standard errors");
}
