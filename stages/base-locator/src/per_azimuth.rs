//! The paper's base locator, one azimuth at a time (docs/method.md §5): the
//! iterated Potter filter (10)–(13) for the base sensor's position relative
//! to the dipole, with the numerical Jacobian (8), then the dipole direction
//! with `|M|` fixed.
//!
//! The a-priori geometry is nominal: the base sensor at its nominal lever
//! arm turned by the encoder angle, its axes those of the turntable, the
//! dipole where the instrument file puts it. Every error of that picture is
//! absorbed into the per-azimuth position, which is why the paper's
//! corrections scatter by centimetres (docs/method.md Table 3); the whole-turn
//! fit ([`crate::joint`]) models those errors instead.

use magpipe_physics::dipole;
use magpipe_physics::potter::PotterFilter;
use nalgebra::{DVector, Rotation3, Vector3};

use crate::geometry::{Nominal, direction};
use crate::reduction::CalibratedStop;

#[derive(Debug, Clone, PartialEq)]
pub struct PerAzimuthConfig {
    /// A-priori σ of each position component, m.
    pub position_sigma_m: f64,
    /// Central-difference step of eq. (8), m.
    pub jacobian_step_m: f64,
    pub max_iterations: usize,
}

impl Default for PerAzimuthConfig {
    fn default() -> Self {
        Self { position_sigma_m: 0.05, jacobian_step_m: 1e-4, max_iterations: 20 }
    }
}

/// One azimuth's result (a row of docs/method.md Table 3).
#[derive(Debug, Clone, PartialEq)]
pub struct AzimuthFix {
    pub azimuth_deg: f64,
    /// Base sensor from the dipole, lab frame, m.
    pub position_m: Vector3<f64>,
    /// Correction to the a-priori position, m.
    pub correction_m: Vector3<f64>,
    pub sigma_m: Vector3<f64>,
    /// `Δ = |Z − B(r)|` of eq. (13) at the result, nT.
    pub residual_nt: f64,
    pub iterations: usize,
    /// The residual grew; the position is the last good one.
    pub diverged: bool,
}

/// The measurement at one stop: the base sensor's source field at the
/// nominal moment, nT, and its per-component variance.
fn measurement(stop: &CalibratedStop, nominal: &Nominal) -> (Vector3<f64>, Vector3<f64>) {
    let m = nominal.moment_am2;
    (stop.slope * m, stop.slope_cov.diagonal() * (m * m))
}

/// Eq. (2) seen by the base sensor with nominal axes at encoder angle `psi`.
fn model(psi_rad: f64, r_m: &Vector3<f64>, moment: &Vector3<f64>) -> Vector3<f64> {
    Rotation3::from_axis_angle(&Vector3::z_axis(), psi_rad).inverse() * dipole::field_nt(r_m, moment)
}

/// Eqs. (9)–(13) at one stop.
pub fn locate(azimuth_deg: f64, stop: &CalibratedStop, nominal: &Nominal, cfg: &PerAzimuthConfig) -> AzimuthFix {
    let psi = azimuth_deg.to_radians();
    let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), psi);
    let moment = direction(nominal.declination_rad, nominal.inclination_rad) * nominal.moment_am2;
    let r0 = rz * nominal.lever_m() - nominal.dipole_m;
    let (z, var) = measurement(stop, nominal);
    let noise = var.sum().sqrt();
    let residual = |r: &Vector3<f64>| (z - model(psi, r, &moment)).norm();
    let mut r = r0;
    let mut delta = residual(&r);
    let mut sigma = Vector3::repeat(cfg.position_sigma_m);
    let (mut iterations, mut diverged) = (0, false);
    for it in 1..=cfg.max_iterations {
        iterations = it;
        // Eq. (8) about the current position; eq. (9) linearised there, with
        // the prior kept at r0 (an iterated, generalised filter).
        let j = rz.inverse().matrix() * dipole::jacobian_position_numeric(&r, &moment, cfg.jacobian_step_m);
        let h0 = model(psi, &r, &moment);
        let mut f = PotterFilter::new(
            DVector::from_column_slice((r0 - r).as_slice()),
            &DVector::repeat(3, cfg.position_sigma_m),
        );
        for c in 0..3 {
            f.update(&DVector::from_column_slice(j.row(c).transpose().as_slice()), z[c] - h0[c], var[c]);
        }
        // Eq. (12).
        let r_new = r + Vector3::new(f.x[0], f.x[1], f.x[2]);
        let d_new = residual(&r_new);
        if d_new.is_nan() || d_new > delta {
            // Eq. (13): stop when the residual stops decreasing; growing
            // well above the noise is divergence.
            diverged = delta > 3.0 * noise;
            break;
        }
        let gain = delta - d_new;
        r = r_new;
        delta = d_new;
        let sd = f.sigma();
        sigma = Vector3::new(sd[0], sd[1], sd[2]);
        if delta <= noise || gain <= 1e-3 * delta {
            break;
        }
    }
    AzimuthFix {
        azimuth_deg,
        position_m: r,
        correction_m: r - r0,
        sigma_m: sigma,
        residual_nt: delta,
        iterations,
        diverged,
    }
}

/// End of docs/method.md §5: the dipole direction (declination, inclination, rad)
/// with `|M|` fixed at its nominal value, by the same filter, from every stop
/// at once. "With the sensor position relative to the source known": each
/// stop's base-sensor position and axes are given by `known` (the whole-turn
/// fit's, since the per-azimuth positions have absorbed the orientation
/// errors and fit any direction exactly). Returns the direction and the RMS
/// residual per stop, nT.
pub fn direction_with_fixed_moment(
    stops: &[&CalibratedStop],
    known: &dyn Fn(usize) -> (Rotation3<f64>, Vector3<f64>),
    nominal: &Nominal,
    cfg: &PerAzimuthConfig,
) -> ((f64, f64), f64) {
    let field = |k: usize, s: (f64, f64)| {
        let (r_lab_platform, r_m) = known(k);
        r_lab_platform.inverse() * dipole::field_nt(&r_m, &(direction(s.0, s.1) * nominal.moment_am2))
    };
    let rms = |s: (f64, f64)| {
        let sum: f64 =
            stops.iter().enumerate().map(|(k, st)| (measurement(st, nominal).0 - field(k, s)).norm_squared()).sum();
        (sum / stops.len().max(1) as f64).sqrt()
    };
    let mut state = (nominal.declination_rad, nominal.inclination_rad);
    let mut best = rms(state);
    for _ in 0..cfg.max_iterations {
        let mut f = PotterFilter::new(DVector::from_vec(vec![0.0, 0.0]), &DVector::repeat(2, 0.1));
        for (k, st) in stops.iter().enumerate() {
            let (z, var) = measurement(st, nominal);
            let h0 = field(k, state);
            let d_dec = (field(k, (state.0 + 1e-6, state.1)) - field(k, (state.0 - 1e-6, state.1))) / 2e-6;
            let d_inc = (field(k, (state.0, state.1 + 1e-6)) - field(k, (state.0, state.1 - 1e-6))) / 2e-6;
            for c in 0..3 {
                f.update(&DVector::from_vec(vec![d_dec[c], d_inc[c]]), z[c] - h0[c], var[c]);
            }
        }
        let next = (state.0 + f.x[0], state.1 + f.x[1]);
        let e = rms(next);
        if e.is_nan() || e >= best {
            break;
        }
        let gain = best - e;
        state = next;
        best = e;
        if gain <= 1e-6 * best {
            break;
        }
    }
    (state, best)
}
