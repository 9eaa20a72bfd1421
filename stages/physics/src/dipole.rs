//! The point magnetic dipole: field (docs/method.md eq. 2), inverse (eq. 3) and
//! Jacobians.
//!
//! `r_m` is always the vector **from the dipole to the observation point**, in
//! metres, in any one frame; the moment `m_am2` and the returned field are in
//! that same frame.

use nalgebra::{Matrix3, Vector3};

/// `μ0 / 4π` expressed so that `B[nT] = K · M[A·m²] / r[m]³`:
/// `1e-7 T·m/A × 1e9 nT/T = 100`.
pub const MU0_OVER_4PI_NT_M3_PER_AM2: f64 = 100.0;

/// Induction of a dipole, docs/method.md eq. (2):
/// `B = (μ0 |M| / (4π |r|³)) (3 e_r e_rᵀ − I) e_M`, in nT.
///
/// Returns NaN components at `r = 0`, where the field is undefined.
pub fn field_nt(r_m: &Vector3<f64>, m_am2: &Vector3<f64>) -> Vector3<f64> {
    let r2 = r_m.norm_squared();
    let r = r2.sqrt();
    let k = MU0_OVER_4PI_NT_M3_PER_AM2 / (r2 * r);
    let e = r_m / r;
    (e * (3.0 * e.dot(m_am2)) - m_am2) * k
}

/// The field of a unit moment along each axis: `B = field_per_moment(r) · M`.
/// This is also the Jacobian `∂B/∂M`, since the field is linear in `M`:
/// `K/|r|³ (3 e_r e_rᵀ − I)`.
pub fn jacobian_moment(r_m: &Vector3<f64>) -> Matrix3<f64> {
    let r2 = r_m.norm_squared();
    let r = r2.sqrt();
    let e = r_m / r;
    (e * e.transpose() * 3.0 - Matrix3::identity()) * (MU0_OVER_4PI_NT_M3_PER_AM2 / (r2 * r))
}

/// Moment of the dipole that produces field `b_nt` at `r_m`, docs/method.md eq. (3):
/// `M = (4π |r|³ / μ0) (3/2 e_r e_rᵀ − I) B`.
pub fn moment_from_field(r_m: &Vector3<f64>, b_nt: &Vector3<f64>) -> Vector3<f64> {
    let r2 = r_m.norm_squared();
    let r = r2.sqrt();
    let e = r_m / r;
    (e * (1.5 * e.dot(b_nt)) - b_nt) * (r2 * r / MU0_OVER_4PI_NT_M3_PER_AM2)
}

/// Analytic Jacobian `∂B/∂r` (nT/m), row = field component, column = position
/// component:
/// `3K/|r|⁵ [ r Mᵀ + M rᵀ + (r·M) I − 5 (r·M) r rᵀ / |r|² ]`.
///
/// Because `r` runs from the dipole to the observer, this is also the
/// magnetic gradient tensor `∂B_i/∂x_j` at the observer. It is symmetric and
/// traceless (the field is curl- and divergence-free away from the source).
pub fn jacobian_position(r_m: &Vector3<f64>, m_am2: &Vector3<f64>) -> Matrix3<f64> {
    let r2 = r_m.norm_squared();
    let r5 = r2 * r2 * r2.sqrt();
    let rm = r_m.dot(m_am2);
    let outer = r_m * m_am2.transpose() + m_am2 * r_m.transpose();
    let radial = r_m * r_m.transpose() * (5.0 * rm / r2);
    (outer + Matrix3::identity() * rm - radial) * (3.0 * MU0_OVER_4PI_NT_M3_PER_AM2 / r5)
}

/// Numerical Jacobian by central differences, docs/method.md eq. (8):
/// `∂B/∂r_j ≈ (B(r + δ e_j) − B(r − δ e_j)) / (2δ)`. The paper's filter uses
/// this form; [`jacobian_position`] is the exact one.
pub fn jacobian_position_numeric(r_m: &Vector3<f64>, m_am2: &Vector3<f64>, step_m: f64) -> Matrix3<f64> {
    let mut j = Matrix3::zeros();
    for axis in 0..3 {
        let mut d = Vector3::zeros();
        d[axis] = step_m;
        let col = (field_nt(&(r_m + d), m_am2) - field_nt(&(r_m - d), m_am2)) / (2.0 * step_m);
        j.set_column(axis, &col);
    }
    j
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rel_err(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
        (a - b).norm() / b.norm()
    }

    #[test]
    fn axial_and_equatorial_fields_match_closed_forms() {
        let m = 100.0;
        for r in [0.5, 2.0, 2.5, 7.0] {
            let moment = Vector3::new(0.0, 0.0, m);
            // On the axis: B = μ0·2M/(4πr³), along M.
            let b_axis = field_nt(&Vector3::new(0.0, 0.0, r), &moment);
            let want_axis = 1e-7 * 2.0 * m / (r * r * r) * 1e9;
            assert!((b_axis.z - want_axis).abs() < 1e-12 * want_axis);
            assert!(b_axis.x.abs() < 1e-12 && b_axis.y.abs() < 1e-12);
            // In the equatorial plane: B = μ0·M/(4πr³), antiparallel to M.
            let b_eq = field_nt(&Vector3::new(r, 0.0, 0.0), &moment);
            let want_eq = -1e-7 * m / (r * r * r) * 1e9;
            assert!((b_eq.z - want_eq).abs() < 1e-12 * want_eq.abs());
            assert!(b_eq.x.abs() < 1e-12 && b_eq.y.abs() < 1e-12);
        }
    }

    #[test]
    fn inverse_recovers_moment() {
        let cases = [
            (Vector3::new(2.1, -0.4, 0.3), Vector3::new(99.6, 9.1, -4.7)),
            (Vector3::new(-0.3, 0.2, -3.0), Vector3::new(-1.0, 50.0, 20.0)),
            (Vector3::new(0.01, 0.0, 0.0), Vector3::new(0.0, 0.0, 1e-3)),
        ];
        for (r, m) in cases {
            let back = moment_from_field(&r, &field_nt(&r, &m));
            assert!((back - m).norm() <= 1e-9 * m.norm(), "{back} vs {m}");
        }
    }

    #[test]
    fn position_jacobian_matches_central_differences() {
        let cases = [
            (Vector3::new(2.5, 0.3, -0.1), Vector3::new(99.5, 9.0, -4.7)),
            (Vector3::new(-1.0, 2.0, 0.5), Vector3::new(0.0, 0.0, 100.0)),
            (Vector3::new(0.4, -0.2, 0.3), Vector3::new(3.0, -2.0, 1.0)),
        ];
        for (r, m) in cases {
            let exact = jacobian_position(&r, &m);
            let numeric = jacobian_position_numeric(&r, &m, 1e-5 * r.norm());
            assert!(rel_err(&numeric, &exact) < 1e-6, "{exact} vs {numeric}");
            // The gradient tensor of a source-free field is symmetric and traceless.
            assert!((exact - exact.transpose()).norm() < 1e-12 * exact.norm());
            assert!(exact.trace().abs() < 1e-12 * exact.norm());
        }
    }

    #[test]
    fn moment_jacobian_matches_central_differences() {
        let r = Vector3::new(1.7, -0.6, 0.9);
        let m0 = Vector3::new(10.0, 20.0, -30.0);
        let exact = jacobian_moment(&r);
        let mut numeric = Matrix3::zeros();
        for axis in 0..3 {
            let mut d = Vector3::zeros();
            d[axis] = 1e-3;
            let col = (field_nt(&r, &(m0 + d)) - field_nt(&r, &(m0 - d))) / 2e-3;
            numeric.set_column(axis, &col);
        }
        assert!(rel_err(&numeric, &exact) < 1e-6);
        assert!((exact * m0 - field_nt(&r, &m0)).norm() < 1e-12 * m0.norm());
    }
}
