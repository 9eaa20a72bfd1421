//! The base locator against the twin's ground truth.

use std::path::Path;

use magpipe_base_locator::geometry::Nominal;
use magpipe_base_locator::per_azimuth::PerAzimuthConfig;
use magpipe_base_locator::reduction::{BenchReducer, ReductionConfig, StopData};
use magpipe_base_locator::{BaseLocation, LocatorConfig, locate};
use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_precal::{PrecalConfig, Precalibrator, Reference};
use magpipe_schemas::calibration::{BENCH_PARAMS, Calibration, ParamGroup};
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

fn harsh_session(seed: u64) -> Run {
    let mut loaded = scenario("paper-bench-harsh.toml");
    loaded.scenario.seed = seed;
    simulate(loaded)
}

fn run_locator(r: &Run) -> BaseLocation {
    locate_with(r, &r.twin.loaded.instrument)
}

fn locate_with(r: &Run, inst: &magpipe_schemas::instrument::Instrument) -> BaseLocation {
    let b = inst.base_index();
    let cfg =
        LocatorConfig { joint: magpipe_base_locator::joint::JointConfig::from_instrument(inst), ..Default::default() };
    locate(&r.stops, b, &inst.base_sensor, &r.precal[b], &Nominal::from_instrument(inst), &cfg).expect("locates")
}

/// The twin's site gradient along its Earth field, `b̂ᵀ G b̂`, nT/m: what
/// the sweep measures (eq. 17b).
fn gradient_along_field(truth: &ParamGroup) -> f64 {
    let g = magpipe_physics::tensor_invariants::tensor(&std::array::from_fn(|i| {
        truth[BENCH_PARAMS[magpipe_base_locator::geometry::index::GRADIENT + i]].value
    }));
    let e = nalgebra::Vector3::new(truth["earth_n_nt"].value, truth["earth_e_nt"].value, truth["earth_d_nt"].value)
        .normalize();
    (e.transpose() * g * e)[0]
}

/// Adds `name`'s error, its square and its σ to `acc`.
fn accumulate(acc: &mut [f64; 3], est: &ParamGroup, truth: &ParamGroup, name: &str) {
    let err = est[name].value - truth[name].value;
    acc[0] += err;
    acc[1] += err * err;
    acc[2] += est[name].sigma.expect("estimated");
}

/// Mean error in standard errors and RMS/σ over `n` sessions.
fn bias_and_ratio(acc: &[f64; 3], n: f64) -> (f64, f64) {
    let sigma = acc[2] / n;
    (acc[0] / n / (sigma / n.sqrt()), (acc[1] / n).sqrt() / sigma)
}

#[test]
fn whole_turn_fit_beats_the_per_azimuth_filter_and_is_honest() {
    let r = simulate(scenario("paper-bench.toml"));
    let loc = run_locator(&r);
    let truth = r.truth.bench.as_ref().unwrap();
    let est = loc.joint.to_group();
    let mut checked = 0;
    for name in BENCH_PARAMS {
        let (Some(t), Some(e)) = (truth.joint.get(name), est.get(name)) else { continue };
        let Some(sigma) = e.sigma.filter(|s| *s > 0.0) else { continue };
        assert!(((e.value - t.value) / sigma).abs() < 4.0, "{name}: {} vs {} (σ {sigma})", e.value, t.value);
        checked += 1;
    }
    assert!(checked >= 12, "{checked} parameters checked");
    // Per azimuth (docs/method.md Table 3): every error of the nominal picture
    // (base tilt, direction, setting) lands in the position, centimetres;
    // the whole turn models them and is sub-millimetre.
    let mut worst_per_azimuth: f64 = 0.0;
    for (f, t) in loc.per_azimuth.iter().zip(&truth.azimuths) {
        assert!(!f.diverged && f.position_m.iter().all(|v| v.is_finite()));
        worst_per_azimuth = worst_per_azimuth.max((f.position_m - nalgebra::Vector3::from(t.position_m)).norm());
    }
    let g = loc.joint.geometry();
    let d_true = nalgebra::Vector3::new(
        truth.joint["dipole_n_m"].value,
        truth.joint["dipole_e_m"].value,
        truth.joint["dipole_d_m"].value,
    );
    let joint_err = (g.dipole_m - d_true).norm();
    eprintln!("per-azimuth worst position error {worst_per_azimuth:.4} m; whole-turn dipole error {joint_err:.5} m");
    assert!(worst_per_azimuth > 0.01 && joint_err < 1e-3, "{worst_per_azimuth} {joint_err}");
    // The swing is said in words, and its size is the truth's: the rows
    // stray from the whole turn as far as they stray from the true positions.
    let swing = loc.per_azimuth_swing().expect("the per-azimuth rows swing");
    eprintln!("{:.4} m vs truth {worst_per_azimuth:.4} m: {}", swing.worst_m, swing.words);
    assert!((swing.worst_m / worst_per_azimuth - 1.0).abs() < 0.1, "{} vs {worst_per_azimuth}", swing.worst_m);
    assert!(swing.words.contains("tilted") && swing.words.contains("whole-turn solution"), "{}", swing.words);
    assert_eq!(loc.to_calibration().per_azimuth_swing, swing.words);
    // The direction with |M| fixed, at the whole turn's positions, agrees
    // with the whole turn's direction.
    let ((dec, _), residual) = loc.per_azimuth_direction;
    assert!((dec - est["dipole_declination_rad"].value).abs() < 1e-4 && residual < 1.0, "{dec} {residual}");
}

/// paper-bench-harsh's source is a coil of 10 cm radius at 2.5 m: fitted
/// as a point dipole, the dipole's distance comes out 1.9 mm long (10 σ,
/// 100-run Monte-Carlo); fitted as the coil its instrument file states
/// (docs/method.md eq. 2a), no bias is left that 12 sessions can see.
#[test]
fn a_coil_fitted_as_the_coil_leaves_the_dipole_distance_unbiased() {
    let seeds = 12;
    let (mut coil_err, mut point_err, mut sigma) = (0.0, 0.0, 0.0);
    for seed in 1..=seeds {
        let r = harsh_session(seed);
        let inst = &r.twin.loaded.instrument;
        assert_eq!(inst.bench.coil_radius_m, 0.1, "harsh-lab-instrument.toml states the coil");
        let truth = r.truth.bench.as_ref().unwrap().joint["dipole_n_m"].value;
        let est = locate_with(&r, inst).joint.to_group();
        coil_err += est["dipole_n_m"].value - truth;
        sigma += est["dipole_n_m"].sigma.unwrap();
        let mut point = inst.clone();
        point.bench.coil_radius_m = 0.0;
        point_err += locate_with(&r, &point).joint.to_group()["dipole_n_m"].value - truth;
    }
    let n = seeds as f64;
    let (coil_mean, point_mean, se) = (coil_err / n, point_err / n, sigma / n / n.sqrt());
    eprintln!(
        "dipole_n mean error: coil {coil_mean:.2e} m, point dipole {point_mean:.2e} m, standard error {se:.1e} m"
    );
    assert!(coil_mean.abs() < 3.0 * se, "fitted as the coil: {coil_mean:e} m, SE {se:e}");
    assert!((1.5e-3..2.3e-3).contains(&point_mean), "as a point dipole (1.9 mm measured): {point_mean:e}");
}

#[test]
fn the_per_azimuth_filter_never_returns_worse_than_its_start() {
    // A measurement no dipole near the a-priori position can make (10⁶ nT):
    // the iteration must stop with a finite position no worse than the
    // a-priori one, and say so if it diverged.
    let r = simulate(scenario("paper-bench.toml"));
    let inst = &r.twin.loaded.instrument;
    let nominal = Nominal::from_instrument(inst);
    let (_, cal) = magpipe_base_locator::base_stops(&r.stops, inst.base_index(), &r.precal[inst.base_index()]);
    let mut bad = cal[0].clone();
    bad.slope *= 1e3;
    let cfg = magpipe_base_locator::per_azimuth::PerAzimuthConfig::default();
    let f = magpipe_base_locator::per_azimuth::locate(0.0, &bad, &nominal, &cfg.clone());
    assert!(f.position_m.iter().all(|v| v.is_finite()) && f.residual_nt.is_finite());
    let f0 =
        magpipe_base_locator::per_azimuth::locate(0.0, &bad, &nominal, &PerAzimuthConfig { max_iterations: 0, ..cfg });
    assert!(f.residual_nt <= f0.residual_nt, "{} > {}", f.residual_nt, f0.residual_nt);
    assert!(f.diverged || f.residual_nt < 10.0, "{f:?}");
}

/// paper-bench-harsh's lab has a 2 nT/m site gradient: across the base
/// sensor's 0.25 m lever its isotropic part reads as a tilt of the base
/// sensor (docs/method.md eq. 13a). Held at zero, the gradient tilts the
/// base by 10 µrad, 13 standard errors over 12 sessions; fitted, with its
/// magnitude along the field as the sweep measures it (to 0.074 nT/m), no
/// bias is left, and the σ are honest. The base sensor's true
/// pre-calibration isolates the turn from the sweep's.
#[test]
fn the_site_gradient_fitted_in_the_turn_leaves_the_base_tilt_unbiased() {
    let seeds = 12;
    let names = ["base_tilt_x_rad", "azimuth_zero_rad", "dipole_declination_rad", "moment_drift_rel_per_s"];
    // Per mode (gradient held, fitted) and name: Σ error, Σ error², Σ σ.
    let mut acc = [[[0.0f64; 3]; 4]; 2];
    for seed in 1..=seeds {
        let r = harsh_session(seed);
        let inst = &r.twin.loaded.instrument;
        let b = inst.base_index();
        let truth = &r.truth.bench.as_ref().unwrap().joint;
        let along = gradient_along_field(truth);
        let nominal = Nominal::from_instrument(inst);
        for (mode, measured) in [None, Some((along, 0.074))].into_iter().enumerate() {
            let mut cfg = LocatorConfig {
                joint: magpipe_base_locator::joint::JointConfig::from_instrument(inst),
                ..Default::default()
            };
            cfg.joint.gradient_along_field = measured;
            let est = locate(&r.stops, b, &inst.base_sensor, &r.twin.sensors[b].precal, &nominal, &cfg)
                .expect("locates")
                .joint
                .to_group();
            for (a, n) in acc[mode].iter_mut().zip(names) {
                accumulate(a, &est, truth, n);
            }
        }
    }
    let stats = |a: &[f64; 3]| bias_and_ratio(a, seeds as f64);
    for (mode, label) in ["held at zero", "fitted"].iter().enumerate() {
        for (a, name) in acc[mode].iter().zip(names) {
            let (z, ratio) = stats(a);
            eprintln!("gradient {label}: {name} bias/SE {z:+.2} RMS/σ {ratio:.2}");
        }
    }
    let (held_z, _) = stats(&acc[0][0]);
    assert!(held_z.abs() > 11.0, "held at zero the gradient tilts the base (13.8 SE measured): {held_z}");
    for (a, name) in acc[1].iter().zip(names) {
        let (z, ratio) = stats(a);
        assert!(z.abs() < 3.0, "{name}: bias/SE {z}");
        assert!((0.6..1.4).contains(&ratio), "{name}: RMS/σ {ratio}");
    }
}

/// The intercepts are weighted with the field model's σ they show (eq.
/// 13c), up to what the instrument file vouches for. The twin's lab field
/// is exactly the model's (uniform gradient, linear drift): weighted with
/// the stated 0.2 nT, the Earth field's vertical component came out with σ
/// 3.7× its scatter (100 harsh runs, RMS/σ 0.27). Here the stated bound is
/// 1 nT, and the same sessions are fitted as they are and with a lab field
/// that wanders from stop to stop by 0.5 nT (added to the base sensor's
/// intercepts): the σ found is the one put in, and the Earth field's and
/// the tilt's σ are honest both ways.
#[test]
fn the_field_model_sigma_is_what_the_intercepts_show() {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let seeds = 12;
    let names = ["earth_d_nt", "base_tilt_x_rad", "base_tilt_y_rad"];
    let wander_nt = [0.0, 0.5];
    // Per wander and name: Σ error, Σ error², Σ σ; and Σ of the σ found.
    let mut acc = [[[0.0f64; 3]; 3]; 2];
    let mut found = [0.0f64; 2];
    for seed in 1..=seeds {
        let r = harsh_session(seed);
        let inst = &r.twin.loaded.instrument;
        let b = inst.base_index();
        let truth = &r.truth.bench.as_ref().unwrap().joint;
        let mut cfg = LocatorConfig {
            joint: magpipe_base_locator::joint::JointConfig::from_instrument(inst),
            ..Default::default()
        };
        cfg.joint.gradient_along_field = Some((gradient_along_field(truth), 0.074));
        cfg.joint.earth_model_sigma_nt = 1.0;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        for (w, &sigma_nt) in wander_nt.iter().enumerate() {
            let mut stops = r.stops.clone();
            let normal = Normal::new(0.0, 1.0).expect("unit normal");
            for st in stops.iter_mut() {
                if let Some(Some(s)) = st.sensors.get_mut(b) {
                    s.intercept += nalgebra::Vector3::from_fn(|_, _| sigma_nt * normal.sample(&mut rng));
                }
            }
            let loc =
                locate(&stops, b, &inst.base_sensor, &r.twin.sensors[b].precal, &Nominal::from_instrument(inst), &cfg)
                    .expect("locates");
            found[w] += loc.joint.field_model_sigma_nt;
            let est = loc.joint.to_group();
            for (a, n) in acc[w].iter_mut().zip(names) {
                accumulate(a, &est, truth, n);
            }
        }
    }
    let n = seeds as f64;
    for (w, &sigma_nt) in wander_nt.iter().enumerate() {
        let mean_found = found[w] / n;
        eprintln!("lab field wandering {sigma_nt} nT: the intercepts show {mean_found:.3} nT");
        for (a, name) in acc[w].iter().zip(names) {
            let (z, ratio) = bias_and_ratio(a, n);
            eprintln!("  {name}: bias/SE {z:+.2} RMS/σ {ratio:.2}");
            assert!(z.abs() < 3.0, "wander {sigma_nt} nT, {name}: bias/SE {z}");
            // Measured 0.90–1.03.
            assert!((0.75..1.25).contains(&ratio), "wander {sigma_nt} nT, {name}: RMS/σ {ratio}");
        }
    }
    // Measured 0.026 and 0.533 nT.
    assert!(found[0] / n < 0.06, "an exact field model shows little: {} nT", found[0] / n);
    assert!((0.43..0.64).contains(&(found[1] / n)), "0.5 nT put in: {} nT found", found[1] / n);
}
