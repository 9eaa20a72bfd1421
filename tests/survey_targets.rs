//! A survey over a buried dipole, corrected and located live: position and
//! moment errors against the twin's truth with the full calibration, with
//! the pre-calibration only and with the passport values.
//!
//! `cargo test --release --test survey_targets -- --nocapture` prints the table.

use std::path::Path;

use magpipe::calibrate::{CalibrateOptions, Calibrator};
use magpipe_correction::{Correction, Level};
use magpipe_locate::{LocateConfig, Locator};
use magpipe_physics::rotation;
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
    let (mut raw, mut truth) = (Vec::new(), Vec::new());
    twin.generate(4096, |r, t| {
        raw.extend_from_slice(r);
        truth.extend_from_slice(t);
        Ok::<_, ()>(())
    })
    .unwrap();
    (twin, raw, truth)
}

/// A located pass in the lab frame: (position error m, moment error A·m²).
fn lab_errors(twin: &Twin, c: &Correction, t: &TargetFrame, truth: &TruthFrame) -> (f64, f64) {
    let b = twin.loaded.instrument.base_index();
    let [h, p, r] = truth.attitude_deg.map(f64::to_radians);
    let r_lab_mech = rotation::from_heading_pitch_roll(h, p, r);
    let r_lab_cal = r_lab_mech * twin.sensors[b].r_platform_cal;
    // The array centre: from the calibrated (platform) frame back to the
    // mechanical one through the base sensor, then into the lab.
    let base = &twin.sensors[b];
    let base_nominal = Vector3::from(twin.loaded.instrument.sensors[b].position_m);
    let centre_mech = base.position_m + base.r_platform_cal * (c.centre_m() - base_nominal);
    let centre_lab = Vector3::from(truth.position_ned_m) + r_lab_mech * centre_mech;
    let pos = centre_lab + r_lab_cal * Vector3::from(t.position_m);
    let m = r_lab_cal * Vector3::from(t.moment_am2);
    let (tp, tm) = twin.targets[0];
    ((pos - tp).norm(), (m - tm).norm())
}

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
        let mut found: Vec<TargetFrame> = sraw.iter().filter_map(|f| loc.push(&c.apply(f))).collect();
        found.extend(loc.finish());
        // The strongest pass (the line right over the target).
        let best = found.iter().max_by(|a, b| a.nss_peak_nt_per_m.total_cmp(&b.nss_peak_nt_per_m));
        let (pe, me, sigma) = match best {
            Some(t) => {
                let (pe, me) = lab_errors(&stwin, &c, t, &struth[t.seq as usize]);
                (pe, me, Vector3::from(t.position_sigma_m).norm())
            }
            None => (f64::NAN, f64::NAN, f64::NAN),
        };
        eprintln!("{name:<22} {:>6} {pe:>16.4} {me:>18.4} {sigma:>14.4}", found.len());
        results.push((found.len(), pe, me, sigma));
    }
    let (full, precal, passport) = (results[0], results[1], results[2]);
    assert!(full.0 >= 3, "the calibrated array sees the target on several lines: {full:?}");
    assert!(full.1 < 0.2 && full.2 < 0.25 * tm.norm(), "full calibration: {full:?}");
    assert!(full.1 < 4.0 * full.3, "the reported σ must cover the error: {full:?}");
    // Without the pose the false gradient (thousands of nT/m) swamps the target.
    assert!(precal.1 > 10.0 && passport.1 > 10.0, "{results:?}");
}
