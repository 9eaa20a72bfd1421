//! Correction against the twin's independent truth (`paper-bench` survey):
//! with the true calibration the corrected vectors equal the true field in
//! the platform frame to within the sensor noise, and on noise-free data the
//! tensor equals the analytic gradient of the true targets at the array
//! centre to within the field's curvature across the array.

use std::path::Path;

use magpipe_correction::{Correction, Level};
use magpipe_physics::{dipole, rotation};
use magpipe_schemas::frame::flags;
use magpipe_schemas::{Phase, RawFrame, TruthFrame};
use magpipe_twin::{LoadedScenario, Scenario, Twin};
use nalgebra::{Matrix3, Rotation3, Vector3};

fn survey(noise: bool) -> (Twin, Vec<RawFrame>, Vec<TruthFrame>) {
    let mut l: LoadedScenario =
        Scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/scenarios/paper-bench.toml"))
            .expect("paper-bench loads");
    l.scenario.precal = None;
    l.scenario.bench = None;
    if !noise {
        l.instrument.noise.fluxgate_nt = 0.0;
        l.instrument.noise.scalar_nt = 0.0;
    }
    let twin = Twin::new(l).expect("twin");
    let (raw, truth) = twin.generate_all();
    (twin, raw, truth)
}

/// `R_platform_sensor` of every sensor from the truth calibration.
fn true_rotations(twin: &Twin) -> Vec<Rotation3<f64>> {
    let cal = twin.truth_calibration();
    twin.loaded
        .instrument
        .sensors
        .iter()
        .map(|s| match cal.sensor(&s.id).and_then(|c| c.pose.as_ref()) {
            Some(p) => rotation::exact(&Vector3::new(
                p.params["rotation_x_rad"].value,
                p.params["rotation_y_rad"].value,
                p.params["rotation_z_rad"].value,
            )),
            None => Rotation3::identity(),
        })
        .collect()
}

#[test]
fn corrected_vectors_equal_the_true_field_to_within_the_noise() {
    let (twin, raw, truth) = survey(true);
    let c = Correction::new(&twin.truth_calibration(), &twin.loaded.instrument, Level::Full).unwrap();
    let rot = true_rotations(&twin);
    let (mut sum2, mut n) = (0.0, 0usize);
    for (r, t) in raw.iter().zip(&truth) {
        assert_eq!(r.phase(), Some(Phase::Survey));
        let out = c.apply(r);
        assert_eq!(out.flags & (flags::TENSOR_INVALID | flags::TENSOR_FROM_THREE), 0);
        for ((r_k, b_true), b_out) in rot.iter().zip(&t.b_true_nt).zip(&out.b_nt) {
            sum2 += (Vector3::from(*b_out) - r_k * Vector3::from(*b_true)).norm_squared();
            n += 3;
        }
    }
    let rms = (sum2 / n as f64).sqrt();
    let sigma = twin.loaded.instrument.noise.fluxgate_nt;
    eprintln!("corrected − true field: RMS {rms:.4} nT per component over {n} ({sigma} nT noise)");
    assert!((rms / sigma - 1.0).abs() < 0.05, "{rms}");
}

#[test]
fn tensor_equals_the_analytic_gradient_of_the_targets_at_the_centre() {
    let (twin, raw, truth) = survey(false);
    let c = Correction::new(&twin.truth_calibration(), &twin.loaded.instrument, Level::Full).unwrap();
    let b = twin.loaded.instrument.base_index();
    let r_base = twin.sensors[b].r_platform_cal;
    // The array centre in the mechanical frame (the mean of true positions).
    let centre_mech = twin.sensors.iter().map(|s| s.position_m).sum::<Vector3<f64>>() / 4.0;
    let field =
        |x: &Vector3<f64>| -> Vector3<f64> { twin.targets.iter().map(|(p, m)| dipole::field_nt(&(x - p), m)).sum() };
    let (mut worst, mut closest): (f64, f64) = (0.0, f64::INFINITY);
    for (r, t) in raw.iter().zip(&truth) {
        let out = c.apply(r);
        let [h, p, rl] = t.attitude_deg.map(f64::to_radians);
        let r_lab_mech = rotation::from_heading_pitch_roll(h, p, rl);
        let r_lab_cal = (r_lab_mech * r_base).matrix().clone_owned();
        let origin = Vector3::from(t.position_ned_m);
        let x = origin + r_lab_mech * centre_mech;
        let g_lab: Matrix3<f64> = twin.targets.iter().map(|(pos, m)| dipole::jacobian_position(&(x - pos), m)).sum();
        let g_true = r_lab_cal.transpose() * g_lab * r_lab_cal;
        // What a linear model cannot hold: the remainder of the true field
        // at each sensor beyond value and gradient at the centre. A
        // least-squares fit over sensors 0.25 m from the centre turns it
        // into a tensor error of at most about remainder / 0.25 m.
        let remainder = twin
            .sensors
            .iter()
            .map(|s| {
                let xs = origin + r_lab_mech * s.position_m;
                (field(&xs) - field(&x) - g_lab * (xs - x)).norm()
            })
            .fold(0.0, f64::max);
        let g = Matrix3::from_row_slice(&out.gradient_matrix().concat());
        let err = (g - g_true).norm();
        let bound = 2.0 * remainder / 0.25;
        assert!(err <= bound, "seq {}: tensor error {err} nT/m, curvature bound {bound}", r.seq);
        worst = worst.max(err / bound);
        closest = closest.min(twin.targets.iter().map(|(p, _)| (x - p).norm()).fold(f64::INFINITY, f64::min));
    }
    eprintln!("{} frames, closest approach {closest:.2} m: worst tensor error / curvature bound {worst:.3}", raw.len());
}

#[test]
fn a_missing_sensor_flags_the_tensor_and_two_invalidate_it() {
    let (twin, mut raw, _) = survey(true);
    let c = Correction::new(&twin.truth_calibration(), &twin.loaded.instrument, Level::Full).unwrap();
    raw[0].b_nt[2] = [f64::NAN; 3];
    raw[0].flags |= flags::dropout(2);
    let one = c.apply(&raw[0]);
    assert!(one.flags & flags::TENSOR_FROM_THREE != 0 && one.flags & flags::dropout(2) != 0);
    assert!(one.b_nt[2].iter().all(|v| v.is_nan()) && one.gradient_nt_per_m.iter().all(|v| v.is_finite()));
    raw[0].flags |= flags::saturated(0);
    let two = c.apply(&raw[0]);
    assert!(two.flags & flags::TENSOR_INVALID != 0);
    assert!(two.gradient_nt_per_m.iter().chain(&two.centre_nt).all(|v| v.is_nan()));
    assert!(two.nss_nt_per_m.is_nan() && two.tensor_norm_nt_per_m.is_nan() && two.fit_residual_nt.is_nan());
}

#[test]
fn batches_give_the_same_bits_as_single_frames_on_every_build() {
    let (twin, mut raw, _) = survey(true);
    let c = Correction::new(&twin.truth_calibration(), &twin.loaded.instrument, Level::Full).unwrap();
    // Some frames with one or two sensors out, not at chunk boundaries.
    for (i, k) in [(5, 1), (70, 3), (71, 0), (200, 2)] {
        raw[i].b_nt[k] = [f64::NAN; 3];
        raw[i].flags |= flags::dropout(k);
    }
    raw[71].flags |= flags::saturated(2);
    let raw = &raw[..1000];
    let mut dispatched = vec![Default::default(); raw.len()];
    let mut portable = vec![Default::default(); raw.len()];
    c.apply_slice(raw, &mut dispatched);
    c.apply_slice_portable(raw, &mut portable);
    for (i, r) in raw.iter().enumerate() {
        let one = c.apply(r);
        assert_eq!(bits(&one), bits(&dispatched[i]), "frame {i}: batch differs from single frame");
        assert_eq!(bits(&one), bits(&portable[i]), "frame {i}: portable build differs");
    }
    assert!(dispatched[71].flags & flags::TENSOR_INVALID != 0 && dispatched[70].flags & flags::TENSOR_FROM_THREE != 0);
}

/// Every field of the frame, floats as their bits (so NaN equals NaN).
fn bits(f: &magpipe_schemas::CorrectedFrame) -> Vec<u64> {
    let floats = f.b_nt.iter().flatten().chain(&f.centre_nt).chain(&f.gradient_nt_per_m).chain([
        &f.t_s,
        &f.tensor_norm_nt_per_m,
        &f.nss_nt_per_m,
        &f.fit_residual_nt,
    ]);
    [f.seq, f.flags as u64, f.phase as u64].into_iter().chain(floats.map(|v| v.to_bits())).collect()
}

#[test]
fn a_calibration_for_another_instrument_is_refused() {
    let (twin, _, _) = survey(false);
    let mut cal = twin.truth_calibration();
    cal.instrument_id = "other".into();
    let e = Correction::new(&cal, &twin.loaded.instrument, Level::Full).unwrap_err().to_string();
    assert!(e.contains("`other`") && e.contains(&twin.loaded.instrument.id), "{e}");
}

#[test]
fn a_precal_of_some_sensors_corrects_those_and_leaves_the_others_out() {
    let (twin, raw, _) = survey(true);
    let inst = &twin.loaded.instrument;
    // The true pre-calibration of the first and third sensor only, as
    // `magpipe precal` writes it for a sweep with two sensors.
    let mut cal = twin.truth_calibration();
    let keep = [inst.sensors[0].id.clone(), inst.sensors[2].id.clone()];
    cal.sensors.retain(|s| keep.contains(&s.id));
    cal.sensors.iter_mut().for_each(|s| s.pose = None);
    cal.base_sensor = keep[0].clone();
    let e = Correction::new(&cal, inst, Level::Full).expect_err("a full correction needs every sensor");
    assert!(e.to_string().contains(&inst.sensors[1].id), "{e}");
    let c = Correction::new(&cal, inst, Level::PrecalOnly).expect("a partial pre-calibration");
    assert_eq!(c.left_out, vec![inst.sensors[1].id.clone(), inst.sensors[3].id.clone()]);
    for r in raw.iter().take(2000) {
        let out = c.apply(r);
        for k in [0, 2] {
            let want = twin.sensors[k].precal.apply(&Vector3::from(r.b_nt[k]));
            assert!((Vector3::from(out.b_nt[k]) - want).norm() < 1e-6, "sensor {k}");
        }
        assert!(out.b_nt[1].iter().chain(&out.b_nt[3]).all(|v| v.is_nan()));
        assert_ne!(out.flags & flags::TENSOR_INVALID, 0, "two sensors make no tensor");
    }
}
