//! Surveys over a buried dipole, corrected and located, against the twin's
//! truth: `cargo bench --bench survey_targets` prints one table, for the
//! full calibration, the pre-calibration only and the passport values.
//!
//! The calibration comes from the bench session of `paper-bench` (seed 1);
//! the surveys are new sessions (seeds 3, 4, …, each its own noise) over the
//! 5 A·m² target 2.5 m below the central line. `MAGPIPE_SURVEY_RUNS` sets
//! how many (default 5). For each survey the strongest pass (the line over
//! the target) is compared with the truth in the lab frame.

use std::path::Path;

use magpipe_calibrate::{CalibrateOptions, Calibrator};
use magpipe_correction::{Correction, Level};
use magpipe_locate::{LocateConfig, Locator};
use magpipe_schemas::calibration::Provenance;
use magpipe_schemas::{RawFrame, TargetFrame, TruthFrame};
use magpipe_twin::{LoadedScenario, Scenario, Twin};
use nalgebra::Vector3;

fn session(seed: u64, survey: bool) -> (Twin, Vec<RawFrame>, Vec<TruthFrame>) {
    let mut l: LoadedScenario =
        Scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/scenarios/paper-bench.toml"))
            .expect("paper-bench loads");
    l.scenario.seed = seed;
    if survey {
        l.scenario.precal = None;
        l.scenario.bench = None;
    } else {
        l.scenario.survey = None;
    }
    let twin = Twin::new(l).expect("twin");
    let (raw, truth) = twin.generate_all();
    (twin, raw, truth)
}

/// Three decimals, or three digits with an exponent when large.
fn num(v: f64) -> String {
    if v.abs() >= 1e4 { format!("{v:.2e}") } else { format!("{v:.3}") }
}

/// Per calibration level, over the surveys: sums for the RMS figures.
#[derive(Default)]
struct Row {
    surveys: usize,
    /// Surveys where the locator reported at least one pass.
    located: usize,
    passes: usize,
    position_sq: f64,
    position_max: f64,
    moment_sq: f64,
    moment_rel_sq: f64,
    sigma_sum: f64,
}

fn main() {
    let runs: u64 = std::env::var("MAGPIPE_SURVEY_RUNS").ok().and_then(|v| v.parse().ok()).unwrap_or(5);
    let (bench_twin, bench_raw, _) = session(1, false);
    let inst = bench_twin.loaded.instrument.clone();
    let mut cal = Calibrator::new(inst.clone(), CalibrateOptions::default()).expect("calibrator");
    bench_raw.iter().for_each(|f| cal.push(f));
    let calibration = cal.finish(Provenance::default()).expect("calibration").calibration;
    let levels = [
        ("full calibration", Correction::new(&calibration, &inst, Level::Full).expect("full")),
        ("pre-calibration only", Correction::new(&calibration, &inst, Level::PrecalOnly).expect("precal")),
        ("passport values", Correction::passport(&inst).expect("passport")),
    ];
    let mut rows: Vec<Row> = levels.iter().map(|_| Row::default()).collect();
    let mut target = (Vector3::zeros(), 0.0);
    for seed in 3..3 + runs {
        let (twin, raw, truth) = session(seed, true);
        target = (twin.targets[0].0, twin.targets[0].1.norm());
        for ((_, c), row) in levels.iter().zip(&mut rows) {
            let mut loc = Locator::new(LocateConfig::default());
            let mut corrected = vec![Default::default(); raw.len()];
            c.apply_slice(&raw, &mut corrected);
            let mut found: Vec<TargetFrame> = corrected.iter().flat_map(|f| loc.push(f)).collect();
            found.extend(loc.finish());
            row.surveys += 1;
            row.passes += found.len();
            let Some(t) = found.iter().max_by(|a, b| a.nss_peak_nt_per_m.total_cmp(&b.nss_peak_nt_per_m)) else {
                continue;
            };
            let at_peak = truth.iter().find(|x| x.seq == t.seq).expect("the peak's truth frame");
            let Some(e) = twin.target_error(c.centre_m(), t, at_peak) else { continue };
            row.located += 1;
            row.position_sq += e.position_m.powi(2);
            row.position_max = row.position_max.max(e.position_m);
            row.moment_sq += e.moment_am2.powi(2);
            row.moment_rel_sq += (e.moment_am2 / e.true_moment_am2).powi(2);
            row.sigma_sum += Vector3::from(t.position_sigma_m).norm();
        }
    }
    println!(
        "{runs} surveys (seeds 3–{}) over a {:.1} A·m² dipole at NED {:?} m, 2.5 m below the central line;",
        2 + runs,
        target.1,
        target.0.as_slice()
    );
    println!("calibration from the bench session of seed 1; the strongest pass of each survey against the truth:");
    println!(
        "{:<22} {:>8} {:>7} {:>12} {:>12} {:>14} {:>10} {:>12}",
        "calibration", "found", "passes", "pos RMS, m", "pos max, m", "|ΔM| RMS, A·m²", "|ΔM|/|M|", "mean σ, m"
    );
    for ((name, _), r) in levels.iter().zip(&rows) {
        let n = r.located.max(1) as f64;
        println!(
            "{name:<22} {:>5}/{:<2} {:>7.1} {:>12} {:>12} {:>14} {:>9}% {:>12}",
            r.located,
            r.surveys,
            r.passes as f64 / r.surveys as f64,
            num((r.position_sq / n).sqrt()),
            num(r.position_max),
            num((r.moment_sq / n).sqrt()),
            num(100.0 * (r.moment_rel_sq / n).sqrt()),
            num(r.sigma_sum / n)
        );
    }
}
