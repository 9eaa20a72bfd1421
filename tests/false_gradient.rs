//! The calibrated array turned in a uniform field — a validation sweep the
//! calibration did not use (another seed: new attitudes and noise) — must
//! show no gradient. Each attitude's tensor is averaged over its 1000
//! samples so the sensor noise alone contributes well under 0.1 nT/m (the
//! true calibration gives that noise-only figure); the systematic false
//! gradient that remains is the calibration's error.
//!
//! `cargo test --release --test false_gradient -- --nocapture` prints the
//! table: full calibration, pre-calibration only, passport values.

use std::path::Path;

use magpipe_calibrate::{CalibrateOptions, Calibrator};
use magpipe_correction::{Correction, Level};
use magpipe_schemas::calibration::{Calibration, Provenance};
use magpipe_schemas::{Phase, RawFrame};
use magpipe_twin::{LoadedScenario, Scenario, Twin};

fn paper_bench() -> LoadedScenario {
    Scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/scenarios/paper-bench.toml"))
        .expect("paper-bench loads")
}

fn frames(loaded: LoadedScenario) -> (Twin, Vec<RawFrame>) {
    let twin = Twin::new(loaded).expect("twin");
    let (raw, _) = twin.generate_all();
    (twin, raw)
}

/// RMS over attitudes and the five components of the per-attitude mean tensor.
fn false_gradient(c: &Correction, sweep: &[RawFrame], per_attitude: usize) -> f64 {
    let (mut sum2, mut n) = (0.0, 0);
    for block in sweep.chunks(per_attitude) {
        let mut mean = [0.0; 5];
        for f in block {
            let g = c.apply(f).gradient_nt_per_m;
            for i in 0..5 {
                mean[i] += g[i] / block.len() as f64;
            }
        }
        sum2 += mean.iter().map(|v| v * v).sum::<f64>();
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
    let diff = tensor_difference(&rows[1].1, &rows[0].1, &sweep, per_attitude);
    eprintln!("  full calibration minus the true one {diff:>10.4} nT/m");
    let (noise, full, precal, passport) = (figures[0].1, figures[1].1, figures[2].1, figures[3].1);
    assert!(noise < 0.1, "noise-only {noise}");
    assert!(full <= 0.5, "full calibration {full}");
    assert!(precal > 10.0 * full && passport > precal, "{figures:?}");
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
    // these attitudes): measured ratio 0.98.
    assert!((0.8..1.2).contains(&(g_full / g_true)), "estimate {g_full} against true {g_true} nT/m");
    // What remains is the calibration's own error in the tensor: measured
    // 0.52 nT/m, mostly the site gradient's pull on the sweep's rotations
    // (docs/method.md §6, "Site gradient"); 0.05 on the clean bench.
    assert!(diff < 0.63, "the estimate's tensor differs from the true calibration's by {diff} nT/m");
}
