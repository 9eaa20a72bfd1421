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
    let (noise, full, precal, passport) = (figures[0].1, figures[1].1, figures[2].1, figures[3].1);
    assert!(noise < 0.1, "noise-only {noise}");
    assert!(full <= 0.5, "full calibration {full}");
    assert!(precal > 10.0 * full && passport > precal, "{figures:?}");
}
