//! The sweep part of the closing check against the twin's truth: with the
//! true poses the sensors agree with the base sensor in the sweep's uniform
//! field to within the noise and the check passes; a pose off by 1 mrad
//! fails it.

use std::path::Path;

use magpipe_physics::pose::RelativePose;
use magpipe_relative_pose::closing::sweep_agreement;
use magpipe_relative_pose::sweep::SweepAccumulator;
use magpipe_schemas::calibration::{ClosingCheck, POSE_PARAMS};
use magpipe_twin::{Scenario, Twin};
use nalgebra::{Matrix3, Rotation3, Vector3};

#[test]
fn a_pose_off_by_a_milliradian_fails_the_sweep_check_and_the_true_one_passes() {
    let mut l =
        Scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/scenarios/paper-bench.toml"))
            .expect("paper-bench loads");
    l.scenario.bench = None;
    l.scenario.survey = None;
    let twin = Twin::new(l).expect("twin");
    let inst = &twin.loaded.instrument;
    let base = inst.base_index();
    // The sweep's frames through the true pre-calibrations.
    let mut sweep = SweepAccumulator::new(base);
    twin.generate(4096, |raw, _| {
        for f in raw {
            let mut c = *f;
            for (k, s) in twin.sensors.iter().enumerate() {
                c.b_nt[k] = s.precal.apply(&Vector3::from(f.b_nt[k])).into();
            }
            sweep.push(&c);
        }
        Ok::<_, ()>(())
    })
    .expect("generate");
    let truth = twin.truth_calibration();
    let reading = |k: usize| -> Matrix3<f64> {
        let Some(p) = truth.sensor(&inst.sensors[k].id).and_then(|s| s.pose.as_ref()) else {
            return Matrix3::identity();
        };
        let v: Vec<f64> = POSE_PARAMS.iter().map(|n| p.params.get(*n).map_or(0.0, |x| x.value)).collect();
        RelativePose {
            rotation_rad: Vector3::new(v[0], v[1], v[2]),
            displacement_m: Vector3::new(v[3], v[4], v[5]),
            cross_angles_rad: std::array::from_fn(|i| v[6 + i]),
        }
        .reading_matrix(true)
    };
    let others: Vec<usize> = (0..inst.sensors.len()).filter(|&k| k != base).collect();
    let check = |perturbed: Option<usize>| {
        let mut c = ClosingCheck {
            passed: true,
            stops: 0,
            position_error_m: 0.0,
            position_tolerance_m: 1.0,
            moment_error_am2: 0.0,
            moment_tolerance_am2: 1.0,
            sweep_excess_nt: None,
            sweep_sensor: None,
            sweep_tolerance_nt: None,
            held_out: None,
        };
        let sensors: Vec<(usize, String, Matrix3<f64>)> = others
            .iter()
            .map(|&k| {
                let mut m = reading(k);
                if perturbed == Some(k) {
                    m = Rotation3::from_axis_angle(&Vector3::x_axis(), 1e-3).matrix() * m;
                }
                (k, inst.sensors[k].id.clone(), m)
            })
            .collect();
        sweep_agreement(&mut c, (&sweep, &[]), inst.base_index(), &sensors, inst.noise.fluxgate_nt);
        c
    };
    let good = check(None);
    let excess = good.sweep_excess_nt.expect("a sweep");
    eprintln!("true poses: excess {excess:.3} nT (tolerance {:?})", good.sweep_tolerance_nt);
    assert!(good.passed && excess < 0.1, "{good:?}");
    let bad = check(Some(others[0]));
    let excess = bad.sweep_excess_nt.expect("a sweep");
    eprintln!("1 mrad off: excess {excess:.2} nT in {:?}", bad.sweep_sensor);
    // 1 mrad of a ~50 000 nT field is ~50 nT on the two axes it turns.
    assert!(!bad.passed && (20.0..29.0).contains(&excess), "{bad:?}");
    assert_eq!(bad.sweep_sensor.as_deref(), Some(inst.sensors[others[0]].id.as_str()));
}
