//! A real sweep: 3000 samples of a hand-rotated LSM9DS1 MEMS magnetometer
//! (`tests/data/lsm9ds1/`, MIT licence, gauss, no scalar sensor, 0.47 G taken as
//! the local field by the data's author). A good nine-parameter fit brings
//! the relative spread of the calibrated magnitude to about 2–3 %.

use std::path::Path;

use magpipe_precal::{PrecalConfig, PrecalError, Precalibrator, Reference, SensorPrecal};
use magpipe_schemas::{Phase, RawFrame};
use nalgebra::Vector3;

const GAUSS_NT: f64 = 1e5;

fn spread(v: &[f64]) -> f64 {
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt() / mean
}

#[test]
fn real_mems_sweep_with_a_fixed_reference_magnitude() {
    let samples: Vec<Vector3<f64>> = sweep_gauss().iter().map(|z| z * GAUSS_NT).collect();
    assert_eq!(samples.len(), 3000);
    let est = precal_of(&samples, 0.47 * GAUSS_NT).expect("calibrates");
    let before: Vec<f64> = samples.iter().map(|z| z.norm()).collect();
    let after: Vec<f64> = samples.iter().map(|z| est.correction.apply(z).norm()).collect();
    let (b, a) = (spread(&before), spread(&after));
    eprintln!(
        "real sweep: magnitude spread {:.2} % raw, {:.2} % calibrated; residual {:.0} nT; gated {}; offsets {:?} nT",
        100.0 * b,
        100.0 * a,
        est.residual_rms_nt,
        est.counts.gated,
        est.correction.offset_nt().as_slice()
    );
    assert!(b > 0.2, "the raw sweep is far off a sphere");
    assert!(a < 0.03, "calibrated spread {a}");
    assert!(est.counts.used > 2900);
}

/// The real sweep's three channels, in gauss as recorded.
fn sweep_gauss() -> Vec<Vector3<f64>> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/lsm9ds1/sweep.csv");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .skip(1)
        .filter_map(|l| {
            let v: Vec<f64> = l.split(',').filter_map(|x| x.trim().parse().ok()).collect();
            (v.len() == 3).then(|| Vector3::new(v[0], v[1], v[2]))
        })
        .collect()
}

/// Pre-calibrates readings `samples` (taken as nT) against a fixed
/// reference. The MEMS noise is tens of nT: the coverage check and the
/// spike gate are set for it.
fn precal_of(samples: &[Vector3<f64>], reference_nt: f64) -> Result<SensorPrecal, PrecalError> {
    let mut cfg = PrecalConfig::new(Reference::Fixed { magnitude_nt: reference_nt }, 300.0);
    cfg.coverage_max_sigma_nt = 500.0;
    let mut p = Precalibrator::new(cfg, &["lsm9ds1".to_string()]);
    for (i, z) in samples.iter().enumerate() {
        let mut f = RawFrame { seq: i as u64, t_s: i as f64, ..Default::default() };
        f.set_phase(Phase::Precal);
        f.b_nt[0] = (*z).into();
        p.push(&f);
    }
    Ok(p.finish()?.remove(0))
}

#[test]
fn readings_or_a_reference_in_gauss_are_refused_naming_the_unit() {
    let gauss = sweep_gauss();
    assert_eq!(gauss.len(), 3000);
    let nt: Vec<Vector3<f64>> = gauss.iter().map(|z| z * GAUSS_NT).collect();
    // Readings left in gauss against a reference in nT.
    let e = precal_of(&gauss, 0.47 * GAUSS_NT).expect_err("gauss readings refused").to_string();
    assert!(e.contains("the readings look like gauss") && e.contains("convert them to nT"), "{e}");
    // Readings in nT against a reference left in gauss.
    let e = precal_of(&nt, 0.47).expect_err("a gauss reference refused").to_string();
    assert!(e.contains("the reference looks like gauss"), "{e}");
    // Readings in raw counts (a 16-bit MEMS at ±4 G: 6842 counts per gauss) name no unit.
    let counts: Vec<Vector3<f64>> = gauss.iter().map(|z| z * 6842.0).collect();
    let e = precal_of(&counts, 0.47 * GAUSS_NT).expect_err("counts refused").to_string();
    assert!(e.contains("not in nT (raw counts"), "{e}");
    // The same readings in nT against the reference in nT calibrate.
    precal_of(&nt, 0.47 * GAUSS_NT).expect("nT against nT calibrates");
}
