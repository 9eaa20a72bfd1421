//! The base locator against the twin's ground truth.

use std::path::Path;

use magpipe_base_locator::geometry::Nominal;
use magpipe_base_locator::reduction::{BenchReducer, ReductionConfig, StopData};
use magpipe_base_locator::{BaseLocation, LocatorConfig, locate};
use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_precal::{PrecalConfig, Precalibrator, Reference};
use magpipe_schemas::calibration::{BENCH_PARAMS, Calibration};
use magpipe_twin::{LoadedScenario, Scenario, Twin};

fn scenario(name: &str) -> LoadedScenario {
    let mut l = Scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/scenarios").join(name))
        .expect("scenario loads");
    l.scenario.survey = None;
    l
}

struct Run {
    twin: Twin,
    truth: Calibration,
    stops: Vec<StopData>,
    precal: Vec<TriangularCorrection>,
}

fn simulate(loaded: LoadedScenario) -> Run {
    let twin = Twin::new(loaded).expect("twin");
    let inst = &twin.loaded.instrument;
    let ids: Vec<String> = inst.sensors.iter().map(|s| s.id.clone()).collect();
    let noise = inst.noise.fluxgate_nt.hypot(inst.noise.scalar_nt);
    let mut p = Precalibrator::new(PrecalConfig::new(Reference::Scalar, noise), &ids);
    let mut r = BenchReducer::new(ReductionConfig {
        stop_tolerance_deg: 0.05,
        min_stop_frames: 20,
        min_moment_rms_am2: 0.1,
        gate: None,
    });
    twin.generate(4096, |raw, _| {
        for f in raw {
            p.push(f);
            r.push(f);
        }
        Ok::<_, ()>(())
    })
    .unwrap();
    let precal = p.finish().expect("precal").into_iter().map(|s| s.correction).collect();
    let (stops, _) = r.finish().expect("reduction");
    Run { truth: twin.truth_calibration(), twin, stops, precal }
}

fn run_locator(r: &Run) -> BaseLocation {
    let inst = &r.twin.loaded.instrument;
    let b = inst.base_index();
    let cfg =
        LocatorConfig { joint: magpipe_base_locator::joint::JointConfig::from_instrument(inst), ..Default::default() };
    locate(&r.stops, b, &inst.base_sensor, &r.precal[b], &Nominal::from_instrument(inst), &cfg).expect("locates")
}

#[test]
fn whole_turn_fit_against_truth() {
    let r = simulate(scenario("paper-bench.toml"));
    let loc = run_locator(&r);
    let truth = &r.truth.bench.as_ref().unwrap().joint;
    let est = loc.joint.to_group();
    eprintln!("chi2/n = {:.3}", loc.joint.fit.chi2_per_measurement());
    for name in BENCH_PARAMS {
        let Some(t) = truth.get(name).map(|p| p.value) else { continue };
        let e = &est[name];
        eprintln!(
            "{name:<24} truth {:>14.7} est {:>14.7} err {:>11.3e} σ {:>9.2e} err/σ {:>6.2} η {:?}",
            t,
            e.value,
            e.value - t,
            e.sigma.unwrap_or(0.0),
            (e.value - t) / e.sigma.unwrap_or(1.0).max(1e-300),
            e.estimability
        );
    }
    for f in &loc.per_azimuth {
        eprintln!(
            "az {:>6.1} corr {:?} residual {:.3} it {}",
            f.azimuth_deg,
            f.correction_m.as_slice(),
            f.residual_nt,
            f.iterations
        );
    }
    eprintln!("per-azimuth direction {:?}", loc.per_azimuth_direction);
    let c = &loc.joint.fit.covariance;
    for i in [1usize, 6, 9] {
        for j in 0..c.ncols() {
            let r = c[(i, j)] / (c[(i, i)] * c[(j, j)]).sqrt();
            if r.abs() > 0.3 && i != j {
                eprintln!("corr {} {} = {r:.3}", loc.joint.params[i].name, loc.joint.params[j].name);
            }
        }
    }
}
