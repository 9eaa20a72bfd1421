//! A survey over a buried dipole, corrected and located live: position and
//! moment errors against the twin's truth with the full calibration, with
//! the pre-calibration only and with the passport values.
//!
//! `cargo bench --bench survey_targets` prints the table over several
//! surveys; this test asserts on one.

use std::path::Path;

use magpipe_calibrate::{CalibrateOptions, Calibrator};
use magpipe_correction::{Correction, Level};
use magpipe_locate::{LocateConfig, Locator};
use magpipe_schemas::calibration::Provenance;
use magpipe_schemas::{RawFrame, TargetFrame, TruthFrame};
use magpipe_twin::{LoadedScenario, Scenario, Twin};
use nalgebra::Vector3;

fn paper_bench() -> LoadedScenario {
    Scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/scenarios/paper-bench.toml"))
        .expect("paper-bench loads")
}

fn frames(loaded: LoadedScenario) -> (Twin, Vec<RawFrame>, Vec<TruthFrame>) {
    let twin = Twin::new(loaded).expect("twin");
    let (raw, truth) = twin.generate_all();
    (twin, raw, truth)
}

/// The position error of this survey with the full calibration, published
/// in the README (tests/integration/docs.rs checks the text).
const POSITION_ERROR_M: f64 = 0.079;

#[test]
fn survey_targets_are_located_and_calibration_matters() {
    let mut cal_session = paper_bench();
    cal_session.scenario.survey = None;
    let (twin, raw, _) = frames(cal_session);
    let inst = twin.loaded.instrument.clone();
    let mut cal = Calibrator::new(inst.clone(), CalibrateOptions::default()).unwrap();
    raw.iter().for_each(|f| cal.push(f));
    let mut calibration = cal.finish(Provenance::default()).unwrap().calibration;
    calibration.to_toml();
    // The survey of another seed (new noise), its truth for the errors.
    let mut survey = paper_bench();
    survey.scenario.seed = 3;
    survey.scenario.precal = None;
    survey.scenario.bench = None;
    let (stwin, sraw, struth) = frames(survey);
    let (tp, tm) = stwin.targets[0];
    eprintln!("target at {:?} m, moment {:.2} A·m²; 5 lines 1.5 m apart, 2.5 m above it", tp.as_slice(), tm.norm());
    eprintln!(
        "{:<22} {:>6} {:>16} {:>18} {:>14}",
        "calibration", "passes", "position err, m", "moment err, A·m²", "reported σ, m"
    );
    let mut results = Vec::new();
    for (name, c) in [
        ("full", Correction::new(&calibration, &inst, Level::Full).unwrap()),
        ("pre-calibration only", Correction::new(&calibration, &inst, Level::PrecalOnly).unwrap()),
        ("passport values", Correction::passport(&inst).unwrap()),
    ] {
        let mut loc = Locator::new(LocateConfig::default());
        let mut found: Vec<TargetFrame> = sraw.iter().flat_map(|f| loc.push(&c.apply(f))).collect();
        found.extend(loc.finish());
        // The strongest pass (the line right over the target).
        let best = found.iter().max_by(|a, b| a.nss_peak_nt_per_m.total_cmp(&b.nss_peak_nt_per_m));
        let (pe, me, sigma) = match best {
            Some(t) => {
                let at_peak = struth.iter().find(|x| x.seq == t.seq).expect("the peak's truth frame");
                let e = stwin.target_error(c.centre_m(), t, at_peak).expect("the twin has a target");
                (e.position_m, e.moment_am2, Vector3::from(t.position_sigma_m).norm())
            }
            None => (f64::NAN, f64::NAN, f64::NAN),
        };
        eprintln!("{name:<22} {:>6} {pe:>16.4} {me:>18.4} {sigma:>14.4}", found.len());
        results.push((found.len(), pe, me, sigma));
    }
    let (full, precal, passport) = (results[0], results[1], results[2]);
    assert!(full.0 >= 3, "the calibrated array sees the target on several lines: {full:?}");
    assert!(full.1 < 1.2 * POSITION_ERROR_M && full.2 < 0.25 * tm.norm(), "full calibration: {full:?}");
    // One survey: its error within a factor of two of its σ, either way.
    assert!((0.5..2.0).contains(&(full.1 / full.3)), "the reported σ against the error: {full:?}");
    // Without the pose the false gradient (thousands of nT/m) swamps the target.
    assert!(precal.1 > 10.0 && passport.1 > 10.0, "{results:?}");
}
