//! Monte-Carlo accuracy of the three calibration stages on the twin
//! (`paper-bench`, survey left out): `cargo bench --bench calibration_mc`.
//! `MAGPIPE_MC_RUNS` sets the number of runs (default 100), each with its
//! own seed (new attitudes, noise, setting errors, moment bias);
//! `MAGPIPE_MC_SCENARIO` another scenario of `examples/scenarios`
//! (`paper-bench-harsh`); `MAGPIPE_MC_FIRST_SEED` the first seed (default 1:
//! a bias seen on seeds 1–100 that is chance moves on 101–200).
//!
//! For every parameter it prints the true value (first run), the mean and
//! RMS error over the runs, the mean reported σ, and the Cramér–Rao bound of
//! the scenario (pre-calibration: from each run's noise-free readings; bench:
//! the whole-turn model's information at the true state; poses: the applied
//! fit's information at the true pose and bench state, the bench's bound
//! carried in; the mean over the runs of the bound's variance). Ratios near 1 in the RMS/CRB and RMS/σ columns
//! mean efficient estimates with honest covariances; `bias/SE`, the mean
//! error over its standard error (mean σ / √runs), beyond ±3 means a bias.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use magpipe_calibrate::compare::compare;
use magpipe_calibrate::{CalibrateOptions, Calibrator};
use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_relative_pose::bench_fit::{PoseConfig, SensorProblem, SensorStop};
use magpipe_schemas::calibration::{BENCH_PARAMS, POSE_PARAMS, PRECAL_PARAMS, Provenance};
use magpipe_schemas::frame::Phase;
use magpipe_twin::{Scenario, Twin};
use nalgebra::{DVector, Vector3};

#[derive(Default)]
struct Acc {
    truth_first: Option<f64>,
    n: f64,
    err: f64,
    err2: f64,
    sigma: f64,
    crb_var: f64,
    crb_n: f64,
}

fn main() {
    let runs: u64 = std::env::var("MAGPIPE_MC_RUNS").ok().and_then(|v| v.parse().ok()).unwrap_or(100);
    let name = std::env::var("MAGPIPE_MC_SCENARIO").unwrap_or_else(|_| "paper-bench".into());
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("examples/scenarios/{name}.toml"));
    let mut acc: BTreeMap<String, Acc> = BTreeMap::new();
    let mut order: Vec<String> = Vec::new();
    let mut direction_err2 = 0.0;
    let mut position_err2 = 0.0;
    let started = Instant::now();
    let first: u64 = std::env::var("MAGPIPE_MC_FIRST_SEED").ok().and_then(|v| v.parse().ok()).unwrap_or(1);
    for seed in first..first + runs {
        let mut loaded = Scenario::load(&path).expect("the scenario loads");
        loaded.scenario.seed = seed;
        loaded.scenario.survey = None;
        let twin = Twin::new(loaded).expect("twin");
        let inst = twin.loaded.instrument.clone();
        let truth = twin.truth_calibration();
        let mut cal = Calibrator::new(inst.clone(), CalibrateOptions::default()).expect("calibrator");
        // Noise-free sweep readings per sensor for the pre-calibration bound.
        let mut clean: Vec<Vec<(Vector3<f64>, f64)>> = vec![Vec::new(); inst.sensors.len()];
        twin.generate(4096, |raw, tf| {
            for (f, t) in raw.iter().zip(tf) {
                cal.push(f);
                if f.phase() == Some(Phase::Precal) {
                    for (k, s) in twin.sensors.iter().enumerate() {
                        if let Some(z) = s.precal.invert(&Vector3::from(t.b_true_nt[k])) {
                            clean[k].push((z, t.scalar_true_nt));
                        }
                    }
                }
            }
            Ok::<_, ()>(())
        })
        .expect("generate");
        let report = cal.finish(Provenance::default()).expect("calibrates");
        // Bounds.
        let mut crb: BTreeMap<String, f64> = BTreeMap::new();
        let noise = inst.noise.fluxgate_nt.hypot(inst.noise.scalar_nt);
        for (k, s) in twin.sensors.iter().enumerate() {
            if let Some(c) = magpipe_precal::cramer_rao(&s.precal, &clean[k], noise) {
                for (j, n) in PRECAL_PARAMS.iter().enumerate() {
                    crb.insert(format!("{}.precal {n}", inst.sensors[k].id), c[(j, j)]);
                }
            }
        }
        let joint = &report.location.joint;
        let tb = truth.bench.as_ref().expect("bench truth");
        let az: Vec<f64> = tb.azimuths.iter().map(|a| a.azimuth_error_deg.unwrap_or(0.0).to_radians()).collect();
        if let Some(x) = joint.state_of(&tb.joint, &az)
            && let Some(c) = joint.cramer_rao(&x)
        {
            for (i, n) in BENCH_PARAMS.iter().enumerate() {
                if c[(i, i)] > 0.0 {
                    crb.insert(format!("bench {n}"), c[(i, i)]);
                }
            }
            // lever_y = radial for the paper geometry (lever along +y).
            crb.insert("bench lever_y_m".into(), c[(3, 3)]);
            // Poses: each applied fit's information at the true pose and
            // bench state, with the bench state's bound carried in.
            for p in &report.poses {
                let k = p.index;
                let cal = report.location.sensor_stops(&report.stops, k, &TriangularCorrection::identity());
                let tp = &truth.sensor(&p.id).and_then(|s| s.pose.as_ref()).expect("pose truth").params;
                let x_true = DVector::from_iterator(12, POSE_PARAMS.iter().map(|n| tp[*n].value));
                let problem = SensorProblem {
                    joint,
                    stops: cal.iter().map(|(j, s)| SensorStop { joint_stop: *j, stop: s }).collect(),
                    nominal_position_m: Vector3::from(inst.sensors[k].position_m),
                    sweep: p.sweep.as_ref(),
                    cfg: PoseConfig::for_instrument(&inst),
                };
                let pc = problem.cramer_rao(p.selected(), &x_true, &x, &c);
                for (i, n) in POSE_PARAMS.iter().enumerate() {
                    if pc[(i, i)] > 0.0 {
                        crb.insert(format!("{}.pose {n}", p.id), pc[(i, i)]);
                    }
                }
            }
        }
        for r in compare(&report.calibration, &truth) {
            let key = format!("{} {}", r.group, r.name);
            if !acc.contains_key(&key) {
                order.push(key.clone());
            }
            let a = acc.entry(key.clone()).or_default();
            a.truth_first.get_or_insert(r.truth);
            a.n += 1.0;
            a.err += r.error();
            a.err2 += r.error() * r.error();
            a.sigma += r.sigma;
            if let Some(v) = crb.get(&key) {
                a.crb_var += v;
                a.crb_n += 1.0;
            }
        }
        let g = report.location.joint.to_group();
        let dir = |dec: f64, inc: f64| Vector3::new(inc.cos() * dec.cos(), inc.cos() * dec.sin(), inc.sin());
        let v = |grp: &magpipe_schemas::calibration::ParamGroup, n: &str| grp[n].value;
        let de = dir(v(&g, "dipole_declination_rad"), v(&g, "dipole_inclination_rad"));
        let dt = dir(v(&tb.joint, "dipole_declination_rad"), v(&tb.joint, "dipole_inclination_rad"));
        direction_err2 += de.angle(&dt).powi(2);
        let pe =
            DVector::from_vec(["dipole_n_m", "dipole_e_m", "dipole_d_m"].map(|n| v(&g, n) - v(&tb.joint, n)).to_vec());
        position_err2 += pe.norm_squared();
    }
    let secs = started.elapsed().as_secs_f64();
    println!("Monte-Carlo over {runs} runs of {name} ({secs:.1} s, {:.2} s per run)", secs / runs as f64);
    println!(
        "{:<34} {:>15} {:>11} {:>11} {:>11} {:>11} {:>8} {:>8} {:>8}",
        "parameter", "true (run 1)", "mean err", "RMS err", "mean σ", "CRB", "RMS/CRB", "RMS/σ", "bias/SE"
    );
    for key in &order {
        let a = &acc[key];
        let rms = (a.err2 / a.n).sqrt();
        let sigma = a.sigma / a.n;
        let crb = (a.crb_n > 0.0).then(|| (a.crb_var / a.crb_n).sqrt());
        println!(
            "{:<34} {:>15.8} {:>11.3e} {:>11.3e} {:>11.3e} {:>11} {:>8} {:>8.2} {:>8.1}",
            key,
            a.truth_first.unwrap_or(f64::NAN),
            a.err / a.n,
            rms,
            sigma,
            crb.map_or("—".into(), |c| format!("{c:.3e}")),
            crb.map_or("—".into(), |c| format!("{:.2}", rms / c)),
            rms / sigma,
            a.err / a.n / (sigma / a.n.sqrt())
        );
    }
    println!(
        "dipole position error RMS (3-D) {:.3} mm; dipole direction error RMS {:.4}°",
        (position_err2 / runs as f64).sqrt() * 1e3,
        (direction_err2 / runs as f64).sqrt().to_degrees()
    );
}
