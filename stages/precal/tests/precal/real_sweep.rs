//! Real sweeps, each kept in `tests/data/` with its licence and a README:
//!
//! - `lsm9ds1/sweep.csv`: 3000 samples of a hand-rotated LSM9DS1 MEMS
//!   magnetometer (MIT), 0.47 G taken as the local field by the data's author;
//! - `hmc5883l/`: a Honeywell HMC5883L (EUPL-1.2) turned through the whole
//!   sphere (8190 samples), and turned twice about its z axis and about its x
//!   axis only (1860 and 1865 samples); the field was not measured.
//!
//! No scalar sensor: the reference is a fixed magnitude. The full-sphere
//! sweeps are scored against an exact nine-parameter fit written here, on
//! its own (geometric misfit, its own parameters and start, finite-difference
//! Levenberg–Marquardt), and on a hold-out; the one-axis turns must be
//! refused whatever noise is claimed.

use std::path::Path;

use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_precal::{PrecalConfig, PrecalError, Precalibrator, Reference, SensorPrecal};
use magpipe_schemas::{Phase, RawFrame};
use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

const GAUSS_NT: f64 = 1e5;

/// A sweep's `x,y,z` (its last three columns), in gauss as recorded.
fn sweep_gauss(file: &str) -> Vec<Vector3<f64>> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(file);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let rows: Vec<Vector3<f64>> = text
        .lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|x| x.trim().parse().expect("a number")).collect();
            Vector3::new(v[v.len() - 3], v[v.len() - 2], v[v.len() - 1])
        })
        .collect();
    assert!(rows.len() > 1000, "{}: {} rows", path.display(), rows.len());
    rows
}

fn sweep_nt(file: &str) -> Vec<Vector3<f64>> {
    sweep_gauss(file).iter().map(|z| z * GAUSS_NT).collect()
}

/// The full-sphere sweeps with the reference magnitude used for each, nT.
/// (No field was measured with the HMC5883L; the relative spread scored
/// here does not depend on the magnitude chosen.)
const FULL_SPHERES: [(&str, f64); 2] = [("lsm9ds1/sweep.csv", 0.47 * GAUSS_NT), ("hmc5883l/full-sphere.csv", 50_000.0)];

/// Pre-calibrates readings `samples` (taken as nT) against a fixed
/// reference, with `claimed_noise_nt` as the configuration's noise.
fn precal_of(samples: &[Vector3<f64>], reference_nt: f64, claimed_noise_nt: f64) -> Result<SensorPrecal, PrecalError> {
    let cfg = PrecalConfig::new(Reference::Fixed { magnitude_nt: reference_nt }, claimed_noise_nt);
    let mut p = Precalibrator::new(cfg, &["sensor".to_string()]);
    for (i, z) in samples.iter().enumerate() {
        let mut f = RawFrame { seq: i as u64, t_s: i as f64, ..Default::default() };
        f.set_phase(Phase::Precal);
        f.b_nt[0] = (*z).into();
        p.push(&f);
    }
    Ok(p.finish()?.remove(0))
}

/// Relative spread (RMS about the mean over the mean) of `|c|`.
fn spread(c: impl Iterator<Item = Vector3<f64>>) -> f64 {
    let n: Vec<f64> = c.map(|v| v.norm()).collect();
    let mean = n.iter().sum::<f64>() / n.len() as f64;
    (n.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n.len() as f64).sqrt() / mean
}

fn spread_after(c: &TriangularCorrection, samples: &[Vector3<f64>]) -> f64 {
    spread(samples.iter().map(|z| c.apply(z)))
}

/// An exact nine-parameter fit, independent of the crate's: `C = A Z − o`
/// with `A` upper triangular, minimising the geometric misfit
/// `Σ (|C| − R)²` by Levenberg–Marquardt with a central-difference
/// Jacobian, from `o` = the readings' mean and `A` a scaled identity.
fn exact_fit(samples: &[Vector3<f64>], reference_nt: f64) -> (Matrix3<f64>, Vector3<f64>) {
    type P = SVector<f64, 9>;
    // `A` dimensionless, `o` in units of the reference.
    let unpack = |p: &P| {
        (Matrix3::new(p[0], p[1], p[2], 0.0, p[3], p[4], 0.0, 0.0, p[5]), Vector3::new(p[6], p[7], p[8]) * reference_nt)
    };
    let residuals = |p: &P| -> Vec<f64> {
        let (a, o) = unpack(p);
        samples.iter().map(|z| (a * z - o).norm() / reference_nt - 1.0).collect()
    };
    let cost = |r: &[f64]| r.iter().map(|x| x * x).sum::<f64>();
    let mean = samples.iter().sum::<Vector3<f64>>() / samples.len() as f64;
    let radius = (samples.iter().map(|z| (z - mean).norm_squared()).sum::<f64>() / samples.len() as f64).sqrt();
    let g = reference_nt / radius;
    let o = g * mean / reference_nt;
    let mut p = P::from([g, 0.0, 0.0, g, 0.0, g, o.x, o.y, o.z]);
    let mut r = residuals(&p);
    let mut lambda = 1e-3;
    for _ in 0..200 {
        let mut jac = vec![[0.0; 9]; samples.len()];
        for j in 0..9 {
            let h = 1e-7 * p[j].abs().max(1e-3);
            let (mut up, mut down) = (p, p);
            up[j] += h;
            down[j] -= h;
            for (row, (a, b)) in jac.iter_mut().zip(residuals(&up).iter().zip(residuals(&down))) {
                row[j] = (a - b) / (2.0 * h);
            }
        }
        let mut jtj = SMatrix::<f64, 9, 9>::zeros();
        let mut jtr = P::zeros();
        for (row, ri) in jac.iter().zip(&r) {
            let v = P::from(*row);
            jtj += v * v.transpose();
            jtr += v * *ri;
        }
        let before = cost(&r);
        loop {
            let damped = jtj + SMatrix::<f64, 9, 9>::from_diagonal(&jtj.diagonal()) * lambda;
            let step = damped.cholesky().expect("positive definite").solve(&(-jtr));
            let trial = p + step;
            let rt = residuals(&trial);
            if cost(&rt) < before {
                p = trial;
                r = rt;
                lambda = (lambda / 3.0).max(1e-12);
                break;
            }
            lambda *= 4.0;
            assert!(lambda < 1e12, "the independent fit stalled");
        }
        if (before - cost(&r)) < 1e-14 * before {
            break;
        }
    }
    unpack(&p)
}

/// Fitted on the first 70 % of a sweep (ours, and the exact fit): the
/// spread on that part and on the rest.
fn hold_out(samples: &[Vector3<f64>], reference_nt: f64) -> ([f64; 2], [f64; 2]) {
    let (first, rest) = samples.split_at(samples.len() * 7 / 10);
    let ours = precal_of(first, reference_nt, 300.0).expect("the first 70 % calibrates").correction;
    let (a, o) = exact_fit(first, reference_nt);
    let exact = |s: &[Vector3<f64>]| spread(s.iter().map(|z| a * z - o));
    ([spread_after(&ours, first), spread_after(&ours, rest)], [exact(first), exact(rest)])
}

#[test]
fn full_sphere_sweeps_match_an_exact_fit_and_hold_out_as_well() {
    for (file, reference_nt) in FULL_SPHERES {
        let samples = sweep_nt(file);
        let est = precal_of(&samples, reference_nt, 300.0).expect("calibrates");
        let (a, o) = exact_fit(&samples, reference_nt);
        let exact = spread(samples.iter().map(|z| a * z - o));
        let ours = spread_after(&est.correction, &samples);
        let ([ours_fit, ours_held], [exact_fit_set, exact_held]) = hold_out(&samples, reference_nt);
        eprintln!(
            "{file}: spread raw {:.3} %, ours {:.4} %, exact fit {:.4} % (ratio {:.4}); first 70 %/rest: ours {:.4} %/{:.4} %, exact fit {:.4} %/{:.4} % (held out, ours/exact {:.3}); residual {:.0} nT, inflation ≤ {:.2}, gated {}",
            100.0 * spread(samples.iter().copied()),
            100.0 * ours,
            100.0 * exact,
            ours / exact,
            100.0 * ours_fit,
            100.0 * ours_held,
            100.0 * exact_fit_set,
            100.0 * exact_held,
            ours_held / exact_held,
            est.residual_rms_nt,
            est.inflation.iter().copied().fold(0.0, f64::max),
            est.counts.gated,
        );
        assert!(spread(samples.iter().copied()) > 5.0 * exact, "{file}: the raw sweep is far off a sphere");
        assert!((ours / exact - 1.0).abs() < 0.02, "{file}: ours {ours}, exact {exact}");
        assert!(
            (ours_fit / exact_fit_set - 1.0).abs() < 0.02,
            "{file}: on the first 70 %: ours {ours_fit}, exact {exact_fit_set}"
        );
        // The rest of a hand-turned sweep holds other turns, which any
        // nine-parameter fit (this one, scipy's) scores 1.3–2× worse than the
        // part it saw (docs/method.md §4): ours must generalise as well as
        // the exact fit.
        assert!((ours_held / exact_held - 1.0).abs() < 0.10, "{file}: held out: ours {ours_held}, exact {exact_held}");
    }
}

/// The mean over samples and axes of `|z − (z₋₁ + z₊₁)/2|`: how far a
/// sample strays from its neighbours' mean by motion and noise, nT.
fn mean_curvature_nt(samples: &[Vector3<f64>]) -> f64 {
    let sum: f64 = samples.windows(3).map(|w| (w[1] - (w[0] + w[2]) / 2.0).abs().sum()).sum();
    sum / (3.0 * (samples.len() - 2) as f64)
}

#[test]
fn the_spike_gate_leaves_clean_real_sweeps_alone_whatever_noise_is_claimed() {
    for (file, reference_nt) in FULL_SPHERES {
        let samples = sweep_nt(file);
        let spike_nt = 60.0 * mean_curvature_nt(&samples);
        eprintln!("{file}: spikes of {spike_nt:.0} nT");
        for claimed in [1.0, 30.0, 300.0] {
            let est = precal_of(&samples, reference_nt, claimed).expect("calibrates");
            eprintln!("{file}, {claimed} nT claimed: {:?}", est.counts);
            // At most 0.01 % of the samples: none of these few thousand.
            assert!(est.counts.gated as f64 <= 1e-4 * samples.len() as f64, "{file}: {:?}", est.counts);
            assert_eq!(est.counts.used + est.counts.gated, samples.len() as u64);
            // The same sweep with 40 spikes on one axis each, 60× the mean
            // |x − (x₋₁ + x₊₁)/2| of the sweep: every one is gated, and
            // nothing else.
            let mut spiked = samples.clone();
            let at: Vec<usize> = (0..40).map(|k| 50 + k * (samples.len() - 100) / 40).collect();
            for (k, &i) in at.iter().enumerate() {
                spiked[i][k % 3] += if k % 2 == 0 { spike_nt } else { -spike_nt };
            }
            let est = precal_of(&spiked, reference_nt, claimed).expect("calibrates");
            assert_eq!(est.counts.gated, 40, "{file}, {claimed} nT claimed: {:?}", est.counts);
        }
    }
}

#[test]
fn real_turns_about_one_axis_are_refused_naming_the_axis_whatever_noise_is_claimed() {
    for (file, axis) in [("hmc5883l/rotate-about-z.csv", "z"), ("hmc5883l/rotate-about-x.csv", "x")] {
        let samples = sweep_nt(file);
        for claimed in [1.0, 300.0, 10_000.0] {
            let e = precal_of(&samples, 50_000.0, claimed).expect_err("one axis only").to_string();
            eprintln!("{file}, {claimed} nT claimed: {e}");
            assert!(e.contains("does not determine") && e.contains("what it would be alone"), "{e}");
            assert!(e.contains(&format!("about its {axis} axis")) && e.contains("Also tilt it"), "{e}");
        }
    }
}

#[test]
fn readings_or_a_reference_in_gauss_are_refused_naming_the_unit() {
    let gauss = sweep_gauss("lsm9ds1/sweep.csv");
    let nt: Vec<Vector3<f64>> = gauss.iter().map(|z| z * GAUSS_NT).collect();
    // Readings left in gauss against a reference in nT.
    let e = precal_of(&gauss, 0.47 * GAUSS_NT, 300.0).expect_err("gauss readings refused").to_string();
    assert!(e.contains("the readings look like gauss") && e.contains("convert them to nT"), "{e}");
    // Readings in nT against a reference left in gauss.
    let e = precal_of(&nt, 0.47, 300.0).expect_err("a gauss reference refused").to_string();
    assert!(e.contains("the reference looks like gauss"), "{e}");
    // Readings in raw counts (a 16-bit MEMS at ±4 G: 6842 counts per gauss) name no unit.
    let counts: Vec<Vector3<f64>> = gauss.iter().map(|z| z * 6842.0).collect();
    let e = precal_of(&counts, 0.47 * GAUSS_NT, 300.0).expect_err("counts refused").to_string();
    assert!(e.contains("not in nT (raw counts"), "{e}");
    // The same readings in nT against the reference in nT calibrate.
    precal_of(&nt, 0.47 * GAUSS_NT, 300.0).expect("nT against nT calibrates");
}
