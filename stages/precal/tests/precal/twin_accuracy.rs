//! Pre-calibration against the twin's ground truth (`paper-bench`).

use std::path::Path;

use magpipe_precal::{PrecalConfig, PrecalError, Precalibrator, Reference, SensorPrecal};
use magpipe_twin::scenario::{Coverage, FaultSpec};
use magpipe_twin::{LoadedScenario, Scenario, Twin};

fn scenario() -> LoadedScenario {
    let mut l =
        Scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/scenarios/paper-bench.toml"))
            .expect("paper-bench loads");
    l.scenario.bench = None;
    l.scenario.survey = None;
    l
}

fn run(loaded: LoadedScenario, reference: Reference) -> (Twin, Result<Vec<SensorPrecal>, PrecalError>) {
    let twin = Twin::new(loaded).expect("twin");
    let ids: Vec<String> = twin.loaded.instrument.sensors.iter().map(|s| s.id.clone()).collect();
    let noise = twin.loaded.instrument.noise.fluxgate_nt.hypot(twin.loaded.instrument.noise.scalar_nt);
    let mut p = Precalibrator::new(PrecalConfig::new(reference, noise), &ids);
    twin.generate(4096, |raw, _| {
        raw.iter().for_each(|f| p.push(f));
        Ok::<_, ()>(())
    })
    .unwrap();
    (twin, p.finish())
}

/// Largest |error| / σ over the nine parameters.
fn worst_normalised_error(twin: &Twin, est: &[SensorPrecal]) -> f64 {
    let mut worst: f64 = 0.0;
    for (k, e) in est.iter().enumerate() {
        for j in 0..9 {
            worst = worst.max((e.correction.x[j] - twin.sensors[k].precal.x[j]).abs() / e.sigma[j]);
        }
    }
    worst
}

#[test]
fn exact_solution_reaches_the_noise_floor_and_the_linearised_one_does_not() {
    let loaded = scenario();
    let noise = loaded.instrument.noise.fluxgate_nt.hypot(loaded.instrument.noise.scalar_nt);
    let (twin, est) = run(loaded, Reference::Scalar);
    let est = est.expect("solves");
    for e in &est {
        eprintln!(
            "{}: residual {:.4} nT (linearised {:.2} nT), {} iterations, {:?}",
            e.id, e.residual_rms_nt, e.linearised_residual_rms_nt, e.iterations, e.counts
        );
        assert!((e.residual_rms_nt / noise - 1.0).abs() < 0.05, "{}: {}", e.id, e.residual_rms_nt);
        assert_eq!(e.counts.used, 30_000);
    }
    // The paper's linearised solution keeps a second-order error that grows
    // with the square of the passport error (largest for s2 here).
    let lin_worst = est.iter().map(|e| e.linearised_residual_rms_nt).fold(0.0, f64::max);
    assert!(lin_worst > 4.0 * noise, "linearised residual {lin_worst}");
    let worst = worst_normalised_error(&twin, &est);
    eprintln!("worst |error|/σ over 36 parameters: {worst:.2}");
    assert!(worst < 4.5, "{worst}");
}

#[test]
fn fixed_reference_magnitude_without_a_scalar_sensor() {
    let loaded = scenario();
    let e = loaded.scenario.earth.field_ned_nt.expect("constant earth");
    let magnitude = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt();
    let (twin, est) = run(loaded, Reference::Fixed { magnitude_nt: magnitude });
    let est = est.expect("solves");
    assert!(worst_normalised_error(&twin, &est) < 4.5);
    assert!(est.iter().all(|e| (e.residual_rms_nt - 1.0).abs() < 0.05));
}

#[test]
fn spikes_and_dropouts_are_gated_and_counted() {
    let mut loaded = scenario();
    loaded.scenario.faults =
        FaultSpec { sensor_dropout_rate: 0.002, scalar_dropout_rate: 0.001, spike_rate: 0.002, spike_nt: 400.0 };
    let (twin, est) = run(loaded, Reference::Scalar);
    let est = est.expect("solves");
    for e in &est {
        // About 60 spikes, 60 dropouts and 30 scalar dropouts per sensor.
        assert!((25..=110).contains(&e.counts.gated), "{:?}", e.counts);
        assert!((25..=110).contains(&e.counts.flagged), "{:?}", e.counts);
        assert!((8..=60).contains(&e.counts.no_reference), "{:?}", e.counts);
        eprintln!("{}: {:?} residual {}", e.id, e.counts, e.residual_rms_nt);
        assert!((e.residual_rms_nt - 1.005).abs() < 0.06, "{}: {}", e.id, e.residual_rms_nt);
    }
    assert!(worst_normalised_error(&twin, &est) < 4.5);
}

#[test]
fn a_sweep_about_one_axis_is_refused_with_the_parameters_it_misses() {
    let mut loaded = scenario();
    let p = loaded.scenario.precal.as_mut().expect("precal");
    p.coverage = Coverage::TwoAxis;
    p.heading_step_deg = Some(15.0);
    p.pitch_deg = Some(vec![0.0]);
    p.dwell_s = 5.0;
    let (_, est) = run(loaded, Reference::Scalar);
    let e = est.expect_err("heading-only sweep").to_string();
    // The twin's sensors are level: the heading turn is about their z axis.
    assert!(e.contains("does not determine") && e.contains("what it would be alone"), "{e}");
    assert!(e.contains("about its z axis") && e.contains("Also tilt it"), "{e}");
}

#[test]
fn a_session_without_a_precal_phase_is_refused() {
    let mut loaded = scenario();
    loaded.scenario.precal = None;
    loaded.scenario.bench =
        Scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/scenarios/paper-bench.toml"))
            .unwrap()
            .scenario
            .bench;
    let (_, est) = run(loaded, Reference::Scalar);
    let e = est.expect_err("no precal").to_string();
    assert!(e.contains("0 usable pre-calibration frames") && e.contains("precal"), "{e}");
}
