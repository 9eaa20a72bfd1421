//! The coverage check judges a sweep by its orientations, never by the noise
//! claimed: synthetic sweeps with known truth (field 50 000 nT at 65°
//! inclination, passport errors of a few hundred nT and a few per cent).

use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_precal::{PrecalConfig, PrecalError, Precalibrator, Reference, SensorPrecal};
use magpipe_schemas::{Phase, RawFrame};
use nalgebra::{Rotation3, UnitQuaternion, Vector3, Vector4};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

const FIELD_NT: f64 = 50_000.0;

fn truth() -> TriangularCorrection {
    TriangularCorrection { x: [300.0, -200.0, 500.0, 0.02, -0.01, 0.03, 0.005, -0.004, 0.002] }
}

/// The Earth field in the lab frame (north, east, down).
fn field_ned() -> Vector3<f64> {
    let i = 65f64.to_radians();
    Vector3::new(i.cos(), 0.0, i.sin()) * FIELD_NT
}

/// Raw readings of a sensor at `attitudes` (sensor to lab), with white
/// noise of `noise_nt` on each axis.
fn readings(attitudes: &[Rotation3<f64>], noise_nt: f64, seed: u64) -> Vec<Vector3<f64>> {
    let t = truth();
    let inv = t.matrix().try_inverse().expect("invertible");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = Normal::new(0.0, noise_nt).expect("normal");
    attitudes
        .iter()
        .map(|r| {
            let b = r.inverse() * field_ned();
            inv * (b + t.offset_nt()) + Vector3::from_fn(|_, _| n.sample(&mut rng))
        })
        .collect()
}

fn precal(z: &[Vector3<f64>], claimed_noise_nt: f64) -> Result<SensorPrecal, PrecalError> {
    let mut p = Precalibrator::new(
        PrecalConfig::new(Reference::Fixed { magnitude_nt: FIELD_NT }, claimed_noise_nt),
        &["s1".to_string()],
    );
    for (i, v) in z.iter().enumerate() {
        let mut f = RawFrame { seq: i as u64, t_s: i as f64 * 0.01, ..Default::default() };
        f.set_phase(Phase::Precal);
        f.b_nt[0] = (*v).into();
        p.push(&f);
    }
    Ok(p.finish()?.remove(0))
}

fn sphere(n: usize, seed: u64) -> Vec<Rotation3<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let g = Normal::new(0.0, 1.0).expect("normal");
    (0..n)
        .map(|_| {
            let q = Vector4::from_fn(|_, _| g.sample(&mut rng));
            UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(q)).to_rotation_matrix()
        })
        .collect()
}

/// A smooth tumble through every orientation (as a sensor turned by hand):
/// heading and roll turn round, pitch swings from nadir to zenith, at rates
/// set by `seed`.
fn tumble(n: usize, seed: u64) -> Vec<Rotation3<f64>> {
    let f = 1.0 + 0.37 * (seed % 7) as f64;
    (0..n)
        .map(|k| {
            let s = std::f64::consts::TAU * k as f64 / n as f64;
            let pitch = std::f64::consts::FRAC_PI_2 * (5.3 * f * s).sin();
            Rotation3::from_euler_angles(2.1 * s + seed as f64, pitch, 3.0 * f * s)
        })
        .collect()
}

/// Two turns in heading, pitch and roll swinging by `wobble_deg`.
fn level_flight(n: usize, wobble_deg: f64) -> Vec<Rotation3<f64>> {
    (0..n)
        .map(|k| {
            let yaw = 4.0 * std::f64::consts::PI * k as f64 / n as f64;
            let w = wobble_deg.to_radians();
            Rotation3::from_euler_angles(w * (2.3 * yaw).cos(), w * (3.1 * yaw).sin(), yaw)
        })
        .collect()
}

const CLAIMS_NT: [f64; 3] = [1.0, 300.0, 10_000.0];

#[test]
fn level_flight_is_refused_whatever_noise_is_claimed() {
    for noise in [1.0, 300.0] {
        for wobble in [0.0, 5.0, 20.0] {
            let z = readings(&level_flight(3000, wobble), noise, 1);
            for claimed in CLAIMS_NT {
                let e = precal(&z, claimed).expect_err("level flight").to_string();
                assert!(e.contains("does not determine"), "{e}");
                assert!(e.contains("about its z axis") && e.contains("Also tilt it"), "±{wobble}°, {noise} nT: {e}");
            }
        }
    }
}

#[test]
fn a_turn_about_a_tilted_axis_is_refused_naming_that_axis() {
    let axis = Vector3::new(0.3, 0.5, 0.8).normalize();
    let turn: Vec<Rotation3<f64>> =
        (0..3000).map(|k| Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), k as f64 * 0.004)).collect();
    for noise in [1.0, 300.0] {
        let z = readings(&turn, noise, 2);
        for claimed in CLAIMS_NT {
            let e = precal(&z, claimed).expect_err("one axis").to_string();
            // The readings' flat direction is the axis, seen through the
            // sensor's few-per-cent errors.
            assert!(e.contains("direction (0.3") && e.contains("hardly change"), "{noise} nT: {e}");
        }
    }
}

#[test]
fn a_noisy_full_sphere_is_accepted_with_honest_sigmas_whatever_noise_is_claimed() {
    let t = truth();
    for claimed in CLAIMS_NT {
        let mut sum_sq = 0.0;
        let mut count = 0.0;
        let mut worst: f64 = 0.0;
        for seed in 0..20 {
            let z = readings(&tumble(2000, seed), 300.0, 200 + seed);
            let e = precal(&z, claimed).expect("a full sphere is accepted");
            assert!((e.residual_rms_nt / 300.0 - 1.0).abs() < 0.06, "residual {}", e.residual_rms_nt);
            assert!(e.inflation.iter().all(|&f| f < 2.0), "{:?}", e.inflation);
            assert_eq!(e.counts.gated, 0, "300 nT of white noise is no spike");
            for j in 0..9 {
                let r = (e.correction.x[j] - t.x[j]) / e.sigma[j];
                sum_sq += r * r;
                count += 1.0;
                worst = worst.max(r.abs());
            }
        }
        // σ honest both ways: the normalised errors' RMS near 1.
        let rms = (sum_sq / count).sqrt();
        eprintln!("claimed {claimed} nT: |error|/σ RMS {rms:.3}, worst {worst:.2} over {count} parameters");
        assert!((0.85..1.15).contains(&rms), "{rms}");
        assert!(worst < 4.0, "{worst}");
    }
}

#[test]
fn a_hemisphere_is_accepted_with_wider_sigmas() {
    let up: Vec<Rotation3<f64>> =
        sphere(8000, 9).into_iter().filter(|r| (r.inverse() * field_ned()).z > 0.0).take(3000).collect();
    let full = precal(&readings(&sphere(3000, 9), 300.0, 10), 300.0).expect("full sphere");
    let half = precal(&readings(&up, 300.0, 10), 300.0).expect("a hemisphere is accepted");
    let worst = |e: &SensorPrecal| e.inflation.iter().copied().fold(0.0, f64::max);
    eprintln!("inflation ≤ {:.2} (full), {:.2} (hemisphere)", worst(&full), worst(&half));
    assert!(worst(&half) > 3.0 * worst(&full) && worst(&half) < 15.0);
    assert!(half.sigma[2] > 3.0 * full.sigma[2], "offset_z σ {} vs {}", half.sigma[2], full.sigma[2]);
}
