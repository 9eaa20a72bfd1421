//! The calibrated array turned in a uniform field — a validation sweep the
//! calibration did not use (another seed: new attitudes and noise) — must
//! show no gradient. Each attitude's tensor is averaged over its 1000
//! samples so the sensor noise alone contributes well under 0.1 nT/m (the
//! true calibration gives that noise-only figure); the systematic false
//! gradient that remains is the calibration's error.
//!
//! `cargo test --release --test integration false_gradient:: -- --nocapture` prints the
//! table: full calibration, pre-calibration only, passport values.

use std::path::Path;

use magpipe_calibrate::{CalibrateOptions, Calibrator};
use magpipe_correction::{Correction, Level};
use magpipe_relative_pose::site_gradient;
use magpipe_schemas::calibration::{Calibration, Provenance};
use magpipe_schemas::{Phase, RawFrame};
use magpipe_twin::{LoadedScenario, Scenario, Twin};
use nalgebra::Vector3;

/// The full calibration's RMS false gradient, published in the README
/// (tests/integration/docs.rs checks the text).
const FALSE_GRADIENT_NT_PER_M: f64 = 0.098;

fn paper_bench() -> LoadedScenario {
    Scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/scenarios/paper-bench.toml"))
        .expect("paper-bench loads")
}

fn frames(loaded: LoadedScenario) -> (Twin, Vec<RawFrame>) {
    let twin = Twin::new(loaded).expect("twin");
    let (raw, _) = twin.generate_all();
    (twin, raw)
}

/// The mean tensor through `c` over one attitude's frames.
fn attitude_mean(c: &Correction, block: &[RawFrame]) -> [f64; 5] {
    let mut mean = [0.0; 5];
    for f in block {
        let g = c.apply(f).gradient_nt_per_m;
        for i in 0..5 {
            mean[i] += g[i] / block.len() as f64;
        }
    }
    mean
}

/// RMS over attitudes and the five components of the per-attitude mean tensor.
fn false_gradient(c: &Correction, sweep: &[RawFrame], per_attitude: usize) -> f64 {
    let (mut sum2, mut n) = (0.0, 0);
    for block in sweep.chunks(per_attitude) {
        sum2 += attitude_mean(c, block).iter().map(|v| v * v).sum::<f64>();
        n += 5;
    }
    (sum2 / n as f64).sqrt()
}

#[test]
fn calibrated_array_shows_no_false_gradient_in_a_uniform_field() {
    // Calibrate on the default session (seed 1).
    let mut cal_session = paper_bench();
    cal_session.scenario.survey = None;
    let (twin, raw) = frames(cal_session);
    let inst = twin.loaded.instrument.clone();
    let mut c = Calibrator::new(inst.clone(), CalibrateOptions::default()).unwrap();
    raw.iter().for_each(|f| c.push(f));
    let mut calibration: Calibration = c.finish(Provenance::default()).unwrap().calibration;
    calibration.to_toml();
    // Validation: another seed's sweep, 60 attitudes × 10 s.
    let mut val = paper_bench();
    val.scenario.seed = 7;
    val.scenario.bench = None;
    val.scenario.survey = None;
    let p = val.scenario.precal.as_mut().unwrap();
    p.attitudes = Some(60);
    p.dwell_s = 10.0;
    let per_attitude = (p.dwell_s * val.scenario.rate_hz) as usize;
    let (vtwin, sweep) = frames(val);
    assert!(sweep.iter().all(|f| f.phase() == Some(Phase::Precal)));
    let truth = vtwin.truth_calibration();
    let rows = [
        ("true calibration (noise only)", Correction::new(&truth, &inst, Level::Full).unwrap()),
        ("full calibration", Correction::new(&calibration, &inst, Level::Full).unwrap()),
        ("pre-calibration only", Correction::new(&calibration, &inst, Level::PrecalOnly).unwrap()),
        ("passport values", Correction::passport(&inst).unwrap()),
    ];
    let figures: Vec<(&str, f64)> =
        rows.iter().map(|(name, c)| (*name, false_gradient(c, &sweep, per_attitude))).collect();
    eprintln!(
        "false gradient in a uniform field, RMS of per-attitude means ({} attitudes × {per_attitude} samples):",
        sweep.len() / per_attitude
    );
    for (name, g) in &figures {
        eprintln!("  {name:<32} {g:>10.4} nT/m");
    }
    // A uniform lab: the sweep's gradient fit does not pass its bar, and
    // nothing is taken out.
    let site = calibration.site_gradient.as_ref().expect("the sweep's gradient is reported");
    assert!(!site.applied, "{site:?}");
    let diff = tensor_difference(&rows[1].1, &rows[0].1, &sweep, per_attitude);
    eprintln!("  full calibration minus the true one {diff:>10.4} nT/m");
    let (noise, full, precal, passport) = (figures[0].1, figures[1].1, figures[2].1, figures[3].1);
    assert!(noise < 0.1, "noise-only {noise}");
    let (lo, hi) = (FALSE_GRADIENT_NT_PER_M / 1.2, FALSE_GRADIENT_NT_PER_M * 1.2);
    assert!((lo..hi).contains(&full), "full calibration {full}");
    assert!(precal > 10.0 * full && passport > precal, "{figures:?}");
    // Measured 0.050 nT/m.
    assert!(diff < 0.06, "the estimate's tensor differs from the true calibration's by {diff} nT/m");
}

/// RMS over attitudes and components of the difference of two corrections'
/// per-attitude mean tensors, nT/m.
fn tensor_difference(a: &Correction, b: &Correction, sweep: &[RawFrame], per_attitude: usize) -> f64 {
    let (mut sum2, mut n) = (0.0, 0);
    for block in sweep.chunks(per_attitude) {
        let mut mean = [0.0; 5];
        for f in block {
            let (ga, gb) = (a.apply(f).gradient_nt_per_m, b.apply(f).gradient_nt_per_m);
            for i in 0..5 {
                mean[i] += (ga[i] - gb[i]) / block.len() as f64;
            }
        }
        sum2 += mean.iter().map(|m| m * m).sum::<f64>();
        n += 5;
    }
    (sum2 / n as f64).sqrt()
}

#[test]
fn on_a_harsh_lab_the_calibrated_array_sees_the_site_gradient_as_the_true_calibration_does() {
    let harsh = || {
        Scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/scenarios/paper-bench-harsh.toml"))
            .expect("harsh loads")
    };
    let mut cal_session = harsh();
    cal_session.scenario.survey = None;
    let (twin, raw) = frames(cal_session);
    let inst = twin.loaded.instrument.clone();
    let mut c = Calibrator::new(inst.clone(), CalibrateOptions::default()).unwrap();
    raw.iter().for_each(|f| c.push(f));
    let calibration: Calibration = c.finish(Provenance::default()).unwrap().calibration;
    let mut val = harsh();
    val.scenario.seed = 7;
    val.scenario.bench = None;
    val.scenario.survey = None;
    val.scenario.faults = Default::default();
    let p = val.scenario.precal.as_mut().unwrap();
    p.dwell_s = 10.0;
    let per_attitude = (p.dwell_s * val.scenario.rate_hz) as usize;
    let (vtwin, sweep) = frames(val);
    let truth = Correction::new(&vtwin.truth_calibration(), &inst, Level::Full).unwrap();
    let full = Correction::new(&calibration, &inst, Level::Full).unwrap();
    let (g_true, g_full) = (false_gradient(&truth, &sweep, per_attitude), false_gradient(&full, &sweep, per_attitude));
    let diff = tensor_difference(&full, &truth, &sweep, per_attitude);
    eprintln!("harsh: tensor RMS true calibration {g_true:.4} nT/m, estimate {g_full:.4}, their difference {diff:.4}");
    // Both see the lab's gradient (2 nT/m at most, a tensor RMS of 0.92 over
    // these attitudes): measured ratio 1.02.
    assert!((0.9..1.1).contains(&(g_full / g_true)), "estimate {g_full} against true {g_true} nT/m");
    // What remains is the calibration's own error in the tensor: measured
    // 0.13 nT/m with the site gradient taken out (docs/method.md eq. 17b–c;
    // 0.52 before it was); 0.05 on the clean bench.
    assert!(diff < 0.15, "the estimate's tensor differs from the true calibration's by {diff} nT/m");
    // Frame by frame the sensors' noise is there too: the calibration's
    // gradient error against the true calibration's on the same frames.
    let (e_true, e_full) =
        (per_frame_error(&truth, &truth, &sweep, per_attitude), per_frame_error(&full, &truth, &sweep, per_attitude));
    eprintln!("harsh: per-frame gradient error true calibration {e_true:.4} nT/m, estimate {e_full:.4}");
    // Measured 1.0012 (the acceptance asks ≤ 1.2): the calibration's 0.13
    // nT/m beside the noise's 2.65.
    assert!(e_full / e_true < 1.005, "per frame {:.4}× the true calibration's error", e_full / e_true);
}

/// Per frame, RMS over frames and components of `c`'s tensor minus the
/// lab's at that attitude — the true calibration's attitude mean, where its
/// noise is averaged away — nT/m: what a survey sees frame by frame.
fn per_frame_error(c: &Correction, truth: &Correction, sweep: &[RawFrame], per_attitude: usize) -> f64 {
    let (mut sum2, mut n) = (0.0, 0);
    for block in sweep.chunks(per_attitude) {
        let lab = attitude_mean(truth, block);
        for f in block {
            let g = c.apply(f).gradient_nt_per_m;
            sum2 += (0..5).map(|i| (g[i] - lab[i]).powi(2)).sum::<f64>();
            n += 5;
        }
    }
    (sum2 / n as f64).sqrt()
}

/// Windows of the calibration session's sweep through `c`, platform frame.
fn sweep_windows(c: &Correction, raw: &[RawFrame], base: usize) -> Vec<site_gradient::Window> {
    let mut w = site_gradient::SweepWindows::new(base);
    for f in raw.iter().filter(|f| f.phase() == Some(Phase::Precal)) {
        w.push_vectors(c.apply(f).b_nt);
    }
    w.finish()
}

/// RMS over windows and components of `a − b`, each window's differences
/// from the base sensor.
fn relative_rms(a: &[Vector3<f64>], b: &[Vector3<f64>]) -> f64 {
    (a.iter().zip(b).map(|(x, y)| (x - y).norm_squared()).sum::<f64>() / (3 * a.len()) as f64).sqrt()
}

#[test]
fn the_sweep_measures_the_site_gradient_and_the_calibration_takes_it_out() {
    let mut session =
        Scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/scenarios/paper-bench-harsh.toml"))
            .expect("harsh loads");
    session.scenario.survey = None;
    let (twin, raw) = frames(session);
    let inst = twin.loaded.instrument.clone();
    let base = inst.base_index();
    let mut c = Calibrator::new(inst.clone(), CalibrateOptions::default()).unwrap();
    raw.iter().for_each(|f| c.push(f));
    let calibration = c.finish(Provenance::default()).unwrap().calibration;
    // The lab's truth: how fast the magnitude changes along and across the field.
    let (g, u) = (twin.earth.gradient_nt_per_m, twin.earth.b0_ned_nt.normalize());
    let along_true = (u.transpose() * g * u)[(0, 0)];
    let across_true = (g * u - along_true * u).norm();
    let site = calibration.site_gradient.as_ref().expect("the sweep's gradient is reported");
    let (along, across) = (&site.along_field_nt_per_m, &site.across_field_nt_per_m);
    let (sa, sc) = (along.sigma.unwrap(), across.sigma.unwrap());
    eprintln!(
        "site gradient along the field {:.3} ± {sa:.3} nT/m (true {along_true:.3}), across {:.3} ± {sc:.3} (true {across_true:.3}), χ²/dof {:.2}, Δχ² {:.0} (needed {:.0}), {} windows",
        along.value, across.value, site.chi2_per_dof, site.chi2_improvement, site.chi2_improvement_needed, site.windows
    );
    assert!(site.applied && site.windows >= 55, "{site:?}");
    // Measured −0.637 ± 0.074 against −0.660, 0.986 ± 0.031 against 0.992.
    assert!((along.value - along_true).abs() < 3.0 * sa && sa < 0.09, "along {along:?} against {along_true}");
    assert!((across.value - across_true).abs() < 3.0 * sc && sc < 0.037, "across {across:?} against {across_true}");
    assert!((0.7..1.2).contains(&site.chi2_per_dof), "χ²/dof {}", site.chi2_per_dof);
    // Per window of the sweep, each sensor's vector relative to the base
    // through the calibration against the true calibration's.
    let positions: Vec<Vector3<f64>> = inst.sensors.iter().map(|s| Vector3::from(s.position_m)).collect();
    let estimate = Correction::new(&calibration, &inst, Level::Full).unwrap();
    let truth = Correction::new(&twin.truth_calibration(), &inst, Level::Full).unwrap();
    let (est_w, true_w) = (sweep_windows(&estimate, &raw, base), sweep_windows(&truth, &raw, base));
    assert_eq!(est_w.len(), true_w.len());
    let others: Vec<usize> = (0..positions.len()).filter(|&k| k != base).collect();
    let relative = |w: &site_gradient::Window, k: usize| w.mean_nt[k] - w.mean_nt[base];
    let error: Vec<Vector3<f64>> = est_w
        .iter()
        .zip(&true_w)
        .flat_map(|(e, t)| others.iter().map(move |&k| relative(e, k) - relative(t, k)))
        .collect();
    let zero = vec![Vector3::zeros(); error.len()];
    let error_rms = relative_rms(&error, &zero);
    // The fit itself, on the true calibration, must find nothing to correct.
    let in_truth = site_gradient::fit(&true_w, base, &positions).expect("the true calibration's windows fit");
    let found: Vec<Vector3<f64>> =
        true_w.iter().flat_map(|w| in_truth.errors.iter().map(move |(_, d, m)| d + m * w.mean_nt[base])).collect();
    let found_rms = relative_rms(&found, &zero);
    eprintln!(
        "relative error of the calibrated array in the sweep {error_rms:.4} nT RMS; the fit finds {found_rms:.4} in the true calibration"
    );
    // Measured 0.064 nT (0.22 before the gradient was taken out) and 0.024.
    assert!(error_rms < 0.077, "relative error {error_rms} nT");
    assert!(found_rms < 0.029, "errors found in the true calibration: {found_rms} nT");
}
