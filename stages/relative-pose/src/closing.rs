//! The closing check (end of docs/method.md §6): the calibrated gradiometer
//! locates the dipole at every bench stop, from the four sensors' source
//! fields at their calibrated positions; the position must match the
//! whole-turn fit's dipole position and the moment the magnitude from the
//! coil current, within tolerances from the covariances; each stop
//! predicted from the others ([`held_out`], eq. 17a); the sweep's vector
//! agreement ([`sweep_agreement`]).

use magpipe_base_locator::joint::JointFit;
use magpipe_base_locator::reduction::CalibratedStop;
use magpipe_physics::least_squares::{self, Options, ParamSpec};
use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_schemas::calibration::{ClosingCheck, HeldOutCheck};
use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

/// How many standard deviations the check allows.
pub const TOLERANCE_SIGMAS: f64 = 4.0;

/// One sensor as calibrated: its pose (identity for the base) and position.
pub struct CalibratedSensor<'a> {
    /// `M` of `C = M B` as the calibration applies it.
    pub reading: Matrix3<f64>,
    pub position_m: Vector3<f64>,
    /// Its stops, by whole-turn stop index.
    pub stops: Vec<(usize, &'a CalibratedStop)>,
}

/// The check's figures.
#[derive(Debug, Clone, PartialEq)]
pub struct Closing {
    pub check: ClosingCheck,
    /// Located dipole position, bench frame, and its covariance.
    pub position_m: Vector3<f64>,
    pub position_cov: Matrix3<f64>,
    pub moment_am2: f64,
    pub moment_sigma_am2: f64,
}

pub fn closing_check(joint: &JointFit, sensors: &[CalibratedSensor], moment_sigma_rel: f64) -> Option<Closing> {
    let g = joint.geometry();
    let n_stops = joint.azimuths_deg.len();
    let m_nom = joint.nominal.moment_am2;
    // Weighted means over stops of the located position (bench frame) and |M|.
    let (mut info, mut info_x) = (Matrix3::zeros(), Vector3::zeros());
    let (mut w_m, mut w_mx) = (0.0, 0.0);
    let mut used = 0u32;
    for k in 0..n_stops {
        let psi = joint.psi_rad(&joint.fit.x, k);
        // Each sensor's field in the platform frame, nT at the nominal moment.
        let mut obs: Vec<(Vector3<f64>, Vector3<f64>, Matrix3<f64>)> = Vec::new();
        for s in sensors {
            let Some((_, st)) = s.stops.iter().find(|(j, _)| *j == k) else { continue };
            let Some(inv) = s.reading.try_inverse() else { continue };
            let cov = inv * st.slope_cov * inv.transpose() * (m_nom * m_nom);
            obs.push((s.position_m, inv * st.slope * m_nom, cov));
        }
        if obs.len() < 3 {
            continue;
        }
        let whiten: Vec<Matrix3<f64>> =
            obs.iter().map(|(_, _, c)| c.cholesky().and_then(|c| c.l().try_inverse()).unwrap_or_default()).collect();
        // Start: the whole-turn geometry in the platform frame.
        let r = g.r_lab_platform(psi);
        let base_lab = g.lab_position(psi, &g.base_position_m);
        let q0 = r.inverse() * (g.dipole_m - base_lab) + g.base_position_m;
        let m0 = r.inverse() * g.moment_per_reading * m_nom;
        let model = |x: &DVector<f64>| {
            let q = Vector3::new(x[0], x[1], x[2]);
            let m = Vector3::new(x[3], x[4], x[5]);
            let mut out = DVector::zeros(3 * obs.len());
            for (i, (p, b, _)) in obs.iter().enumerate() {
                out.rows_mut(3 * i, 3).copy_from(&(whiten[i] * (g.source_at(&(p - q), &m) - b)));
            }
            out
        };
        let specs: Vec<ParamSpec> = ["q_x", "q_y", "q_z", "m_x", "m_y", "m_z"]
            .iter()
            .zip(q0.iter().chain(m0.iter()))
            .enumerate()
            .map(|(i, (n, v))| ParamSpec::new(*n, *v, f64::INFINITY, if i < 3 { 1e-6 } else { 1e-5 }))
            .collect();
        let Ok(fit) = least_squares::fit(&model, &specs, Options::default()) else { continue };
        let q = Vector3::new(fit.x[0], fit.x[1], fit.x[2]);
        let m = Vector3::new(fit.x[3], fit.x[4], fit.x[5]);
        // Into the bench frame.
        let pos = g.lab_position(psi, &q);
        let cq = fit.covariance.fixed_view::<3, 3>(0, 0).into_owned();
        let c_lab = r.matrix() * cq * r.matrix().transpose();
        let Some(i_lab) = c_lab.try_inverse() else { continue };
        info += i_lab;
        info_x += i_lab * pos;
        let e = m / m.norm();
        let var_m = (e.transpose() * fit.covariance.fixed_view::<3, 3>(3, 3) * e)[(0, 0)];
        w_m += 1.0 / var_m;
        w_mx += m.norm() / var_m;
        used += 1;
    }
    let position_cov = info.try_inverse()?;
    let position_m = position_cov * info_x;
    let moment_am2 = w_mx / w_m;
    let moment_sigma_am2 = (1.0 / w_m).sqrt();
    let dp = joint.fit.covariance.fixed_view::<3, 3>(0, 0).into_owned();
    let position_error_m = (position_m - g.dipole_m).norm();
    let position_tolerance_m = TOLERANCE_SIGMAS * (position_cov.trace() + dp.trace()).sqrt();
    let moment_error_am2 = moment_am2 - m_nom;
    let moment_tolerance_am2 = TOLERANCE_SIGMAS * moment_sigma_am2.hypot(moment_sigma_rel * m_nom);
    let passed = position_error_m <= position_tolerance_m && moment_error_am2.abs() <= moment_tolerance_am2;
    Some(Closing {
        check: ClosingCheck {
            passed,
            stops: used,
            position_error_m,
            position_tolerance_m,
            moment_error_am2,
            moment_tolerance_am2,
            sweep_excess_nt: None,
            sweep_sensor: None,
            sweep_tolerance_nt: None,
            held_out: None,
        },
        position_m,
        position_cov,
        moment_am2,
        moment_sigma_am2,
    })
}

/// Each stop of the turn predicted by the calibration under test without
/// it (docs/method.md eq. 17a): the whole-turn geometry fitted to the other
/// stops, the stop's turntable angle from the base sensor's source and Earth
/// fields there, then every sensor's source field through its applied pose
/// at its calibrated position, against what it measured. The covariance of
/// a stop's misfit is the measurements' plus the geometry's (the held-out
/// fit's covariance and the angle's σ, carried through the prediction); a
/// calibrated pose is judged by what it predicts, not by its own σ. Fails
/// when `χ²/dof` exceeds 1 by more than [`TOLERANCE_SIGMAS`] of one stop's spread.
/// `None` with fewer than four stops.
pub fn held_out(joint: &JointFit, sensors: &[CalibratedSensor], base: usize) -> Option<HeldOutCheck> {
    let n_stops = joint.stops().len();
    if n_stops < 4 {
        return None;
    }
    let m_nom = joint.nominal.moment_am2;
    let (mut chi2, mut dof, mut used) = (0.0, 0.0, 0u32);
    let (mut field, mut field_exp, mut n_field) = (0.0, 0.0, 0.0);
    let (mut grad, mut grad_exp, mut n_grad) = (0.0, 0.0, 0.0);
    let mut worst = (f64::NAN, f64::NEG_INFINITY);
    for k in 0..n_stops {
        let Ok(fit) = joint.without_stop(k) else { continue };
        let stop = &joint.stops()[k];
        let Ok((psi, psi_sigma)) = fit.held_out_psi(stop) else { continue };
        let here: Vec<(usize, &CalibratedSensor, &CalibratedStop)> = sensors
            .iter()
            .enumerate()
            .filter_map(|(i, s)| s.stops.iter().find(|(j, _)| *j == k).map(|(_, st)| (i, s, *st)))
            .collect();
        if here.len() < 2 {
            continue;
        }
        let dt_s = stop.t_mean_s - fit.t_ref_s;
        let predict = |x: &DVector<f64>, psi: f64| {
            let g = magpipe_base_locator::geometry::Geometry::from_state(x, &fit.basis, &fit.nominal);
            let mut out = DVector::zeros(3 * here.len());
            for (a, (_, s, _)) in here.iter().enumerate() {
                out.rows_mut(3 * a, 3).copy_from(&(s.reading * g.source_field(psi, dt_s, &s.position_m) * m_nom));
            }
            out
        };
        let x = &fit.fit.x;
        let pred = predict(x, psi);
        let mut misfit = DVector::zeros(pred.len());
        let mut cov = DMatrix::zeros(pred.len(), pred.len());
        for (a, (_, _, st)) in here.iter().enumerate() {
            misfit.rows_mut(3 * a, 3).copy_from(&(st.slope * m_nom - pred.rows(3 * a, 3)));
            cov.view_mut((3 * a, 3 * a), (3, 3)).copy_from(&(st.slope_cov * (m_nom * m_nom)));
        }
        let steps: Vec<f64> = fit.params.iter().map(|p| if p.free { p.step } else { 0.0 }).collect();
        let jx = least_squares::numeric_jacobian(&|x| predict(x, psi), x, &steps, pred.len());
        let h = 1e-7;
        let jpsi = (predict(x, psi + h) - predict(x, psi - h)) / (2.0 * h);
        cov += &jx * fit.covariance() * jx.transpose() + &jpsi * jpsi.transpose() * psi_sigma.powi(2);
        let Some(inv) = cov.clone().try_inverse() else { continue };
        let c = (misfit.transpose() * &inv * &misfit)[(0, 0)];
        let d = (pred.len() - 1) as f64;
        chi2 += c;
        dof += d;
        used += 1;
        if c / d > worst.1 {
            worst = (stop.azimuth_deg, c / d);
        }
        let Some(b) = here.iter().position(|(i, _, _)| *i == base) else { continue };
        for (a, (i, s, _)) in here.iter().enumerate() {
            if *i == base {
                continue;
            }
            field += misfit.rows(3 * a, 3).norm_squared();
            field_exp += cov.view((3 * a, 3 * a), (3, 3)).trace();
            n_field += 3.0;
            let d_m = (s.position_m - here[b].1.position_m).norm();
            let diff = misfit.rows(3 * a, 3) - misfit.rows(3 * b, 3);
            let var = cov.view((3 * a, 3 * a), (3, 3)).trace() + cov.view((3 * b, 3 * b), (3, 3)).trace()
                - 2.0 * cov.view((3 * a, 3 * b), (3, 3)).trace();
            grad += diff.norm_squared() / (d_m * d_m);
            grad_exp += var / (d_m * d_m);
            n_grad += 3.0;
        }
    }
    if used == 0 || n_field == 0.0 {
        return None;
    }
    let chi2_per_dof = chi2 / dof;
    // The stops share the geometry fitted from the others, so their χ² are
    // not independent: the limit takes the spread of one stop's.
    let chi2_per_dof_limit = 1.0 + TOLERANCE_SIGMAS * (2.0 * f64::from(used) / dof).sqrt();
    Some(HeldOutCheck {
        passed: chi2_per_dof <= chi2_per_dof_limit,
        stops: used,
        chi2_per_dof,
        chi2_per_dof_limit,
        field_rms_nt: (field / n_field).sqrt(),
        field_expected_nt: (field_exp / n_field).sqrt(),
        gradient_rms_nt_per_m: (grad / n_grad).sqrt(),
        gradient_expected_nt_per_m: (grad_exp / n_grad).sqrt(),
        worst_azimuth_deg: worst.0,
        worst_chi2_per_dof: worst.1,
    })
}

/// The sweep part of the closing check: each sensor's field, through its
/// applied pose, against the base sensor's over the pre-calibration sweep.
/// A pose error `δ` (rad) in a field `B` leaves `≈ δ B` in every frame; the
/// best rotation leaves noise and field non-uniformity, which are no fault
/// of the pose. Fails the check when the excess of the worst sensor is above
/// [`TOLERANCE_SIGMAS`] × the fluxgate noise.
/// `corrections` are applied to the sums first (identities for sums of
/// pre-calibrated frames).
pub fn sweep_agreement(
    check: &mut ClosingCheck,
    (sweep, corrections): (&crate::sweep::SweepAccumulator, &[TriangularCorrection]),
    base: usize,
    sensors: &[(usize, String, Matrix3<f64>)],
    fluxgate_noise_nt: f64,
) {
    let identity = TriangularCorrection::identity();
    let correction = |k: usize| corrections.get(k).unwrap_or(&identity);
    let worst = sensors
        .iter()
        .filter_map(|(k, id, m)| {
            let (rms, best) = sweep.agreement_rms_nt_given(*k, m, correction(*k), correction(base))?;
            Some((id, (rms * rms - best * best).max(0.0).sqrt()))
        })
        .max_by(|a, b| a.1.total_cmp(&b.1));
    let Some((id, excess)) = worst else { return };
    let tolerance = TOLERANCE_SIGMAS * fluxgate_noise_nt;
    check.sweep_excess_nt = Some(excess);
    check.sweep_sensor = Some(id.clone());
    check.sweep_tolerance_nt = Some(tolerance);
    check.passed &= excess <= tolerance;
}
