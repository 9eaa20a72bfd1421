//! The linear-field fit across the array: `B(x) = B₀ + G (x − x_c)` with `G`
//! symmetric and traceless (a source-free field), eight unknowns from the
//! usable sensors' three components each, in least squares. The fit is a
//! fixed linear map for a given set of usable sensors, computed once per
//! subset ([`TensorFit`]), so a frame costs one 8×12 product.

use magpipe_schemas::frame::N_SENSORS;
use nalgebra::{DMatrix, Matrix3, SMatrix, Vector3};

/// Unknowns: `B₀` (3) and `G_xx, G_xy, G_xz, G_yy, G_yz`.
const UNKNOWNS: usize = 8;

/// `G` from its five independent components.
pub fn tensor(g: &[f64; 5]) -> Matrix3<f64> {
    Matrix3::new(g[0], g[1], g[2], g[1], g[3], g[4], g[2], g[4], -g[0] - g[3])
}

/// The least-squares map of one subset of sensors.
#[derive(Debug, Clone)]
struct Projector {
    /// `(DᵀD)⁻¹Dᵀ`, columns for the 12 components (zero for unused sensors).
    p: SMatrix<f64, UNKNOWNS, { 3 * N_SENSORS }>,
    used: usize,
}

/// The fit for every subset of usable sensors (indexed by a bit mask).
#[derive(Debug, Clone)]
pub struct TensorFit {
    /// Positions relative to the array centre, platform frame, m.
    pub offsets_m: [Vector3<f64>; N_SENSORS],
    pub centre_m: Vector3<f64>,
    projectors: Vec<Option<Projector>>,
}

/// One fitted frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fitted {
    pub centre_nt: Vector3<f64>,
    pub gradient: [f64; 5],
    pub residual_nt: f64,
    pub sensors_used: usize,
}

impl TensorFit {
    /// For sensors at `positions_m` (platform frame).
    pub fn new(positions_m: &[Vector3<f64>; N_SENSORS]) -> Self {
        let centre_m = positions_m.iter().sum::<Vector3<f64>>() / N_SENSORS as f64;
        let offsets_m = positions_m.map(|p| p - centre_m);
        let projectors = (0..1usize << N_SENSORS).map(|mask| projector(&offsets_m, mask)).collect();
        Self { offsets_m, centre_m, projectors }
    }

    /// Fits the sensors whose bit is set in `mask` (`b_nt[k]` of the others
    /// is ignored). `None` when that subset does not determine the model.
    pub fn fit(&self, b_nt: &[[f64; 3]; N_SENSORS], mask: usize) -> Option<Fitted> {
        let pr = self.projectors.get(mask)?.as_ref()?;
        let mut z = SMatrix::<f64, { 3 * N_SENSORS }, 1>::zeros();
        for k in 0..N_SENSORS {
            if mask & (1 << k) != 0 {
                for a in 0..3 {
                    z[3 * k + a] = b_nt[k][a];
                }
            }
        }
        let u = pr.p * z;
        // The residual from the model itself: B₀ + G r_k at each sensor.
        let b0 = Vector3::new(u[0], u[1], u[2]);
        let g = tensor(&[u[3], u[4], u[5], u[6], u[7]]);
        let mut r2 = 0.0;
        for (k, (b, r)) in b_nt.iter().zip(&self.offsets_m).enumerate() {
            if mask & (1 << k) != 0 {
                r2 += (b0 + g * r - Vector3::from(*b)).norm_squared();
            }
        }
        let n = 3 * pr.used;
        Some(Fitted {
            centre_nt: Vector3::new(u[0], u[1], u[2]),
            gradient: [u[3], u[4], u[5], u[6], u[7]],
            residual_nt: (r2 / n as f64).sqrt(),
            sensors_used: pr.used,
        })
    }
}

fn projector(offsets: &[Vector3<f64>; N_SENSORS], mask: usize) -> Option<Projector> {
    let used = (0..N_SENSORS).filter(|k| mask & (1 << k) != 0).count();
    if 3 * used < UNKNOWNS {
        return None;
    }
    let mut d = SMatrix::<f64, { 3 * N_SENSORS }, UNKNOWNS>::zeros();
    for (k, r) in offsets.iter().enumerate() {
        if mask & (1 << k) == 0 {
            continue;
        }
        for i in 0..3 {
            let row = 3 * k + i;
            d[(row, i)] = 1.0;
            // ∂(G r)_i / ∂g for g = (xx, xy, xz, yy, yz), zz = −xx − yy.
            let dg: [[f64; 3]; 5] =
                [[r.x, 0.0, -r.z], [r.y, r.x, 0.0], [r.z, 0.0, r.x], [0.0, r.y, -r.z], [0.0, r.z, r.y]];
            for (c, coeff) in dg.iter().enumerate() {
                d[(row, 3 + c)] = coeff[i];
            }
        }
    }
    let dd = DMatrix::from_column_slice(3 * N_SENSORS, UNKNOWNS, d.as_slice());
    let normal = dd.tr_mul(&dd);
    // A rank-deficient subset (e.g. collinear sensors) does not determine G.
    let svd = normal.clone().svd(false, false);
    let (max, min) = svd.singular_values.iter().fold((0.0f64, f64::INFINITY), |(a, b), &s| (a.max(s), b.min(s)));
    if min.is_nan() || min <= 1e-10 * max {
        return None;
    }
    let pinv = normal.try_inverse()? * dd.transpose();
    Some(Projector { p: SMatrix::from_column_slice(pinv.as_slice()), used })
}

#[cfg(test)]
mod tests {
    use super::*;
    use magpipe_physics::dipole;

    fn cross() -> [Vector3<f64>; N_SENSORS] {
        [
            Vector3::new(0.25, 0.0, 0.0),
            Vector3::new(0.0, 0.25, 0.0),
            Vector3::new(-0.25, 0.0, 0.0),
            Vector3::new(0.0, -0.25, 0.0),
        ]
    }

    #[test]
    fn a_linear_field_is_recovered_exactly_from_four_or_three_sensors() {
        let g = [12.0, -3.0, 7.5, -4.0, 2.0];
        let b0 = Vector3::new(18_000.0, -2_000.0, 47_000.0);
        let pos = cross().map(|p| p + Vector3::new(0.02, -0.01, 0.015));
        let fit = TensorFit::new(&pos);
        let b = pos.map(|p| (b0 + tensor(&g) * (p - fit.centre_m)).into());
        for mask in [0b1111, 0b0111, 0b1011, 0b1101, 0b1110] {
            let f = fit.fit(&b, mask).expect("determined");
            assert!((f.centre_nt - b0).norm() < 1e-8, "{mask:b}");
            for (got, want) in f.gradient.iter().zip(&g) {
                assert!((got - want).abs() < 1e-8, "{mask:b}: {got} vs {want}");
            }
            assert!(f.residual_nt < 1e-8);
        }
        assert!(fit.fit(&b, 0b0011).is_none(), "two sensors cannot determine eight unknowns");
    }

    #[test]
    fn a_dipole_tensor_matches_the_analytic_gradient_at_the_centre() {
        // Independent truth: the analytic position Jacobian (= gradient
        // tensor) at the centre. The linear fit's error is the field's
        // curvature across the array, O((d/r)²).
        let fit = TensorFit::new(&cross());
        let src = Vector3::new(4.0, 1.0, 2.0);
        let m = Vector3::new(20.0, -40.0, 60.0);
        let b = cross().map(|p| dipole::field_nt(&(p - src), &m).into());
        let f = fit.fit(&b, 0b1111).unwrap();
        let want = dipole::jacobian_position(&(fit.centre_m - src), &m);
        let got = tensor(&f.gradient);
        let rel = (got - want).norm() / want.norm();
        let d_over_r: f64 = 0.25 / (fit.centre_m - src).norm();
        assert!(rel < 3.0 * d_over_r * d_over_r, "relative tensor error {rel}");
        let b_centre = dipole::field_nt(&(fit.centre_m - src), &m);
        assert!((f.centre_nt - b_centre).norm() < 3.0 * d_over_r * d_over_r * b_centre.norm());
    }
}
