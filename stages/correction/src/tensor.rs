//! The linear-field fit across the array: `B(x) = B₀ + G (x − x_c)` with `G`
//! symmetric and traceless (a source-free field), eight unknowns from the
//! usable sensors' three components each, in least squares. The fit is a
//! fixed linear map for a given set of usable sensors, computed once per
//! subset ([`TensorFit`]). So is the misfit: its components along an
//! orthonormal basis of the measurements the model cannot explain (the
//! orthogonal complement of the design matrix's columns, 3·used − 8 of
//! them) have the residual's norm. A frame costs one 12×12 product.

use magpipe_schemas::frame::N_SENSORS;
use nalgebra::{DMatrix, SMatrix, Vector3};

/// Unknowns: `B₀` (3) and `G_xx, G_xy, G_xz, G_yy, G_yz`.
const UNKNOWNS: usize = 8;
/// Measured components.
const COMPONENTS: usize = 3 * N_SENSORS;

/// The least-squares map of one subset of sensors.
#[derive(Debug, Clone)]
struct Projector {
    /// Column `i` of the 12×12 map, for component `i` (zero for unused
    /// sensors): rows 0..8 `(DᵀD)⁻¹Dᵀ`, rows 8.. an orthonormal basis of the
    /// residual space (zero rows where it has fewer dimensions). Plain
    /// arrays, column by column, so the product compiles to straight vector
    /// code.
    columns: [[f64; COMPONENTS]; COMPONENTS],
    used: usize,
    /// `1 / (3 used)`: the mean over the components fitted.
    per_component: f64,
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
    /// Mean square misfit per component, nT² (its root is
    /// [`Fitted::residual_nt`]; the root is left to the caller, who can take
    /// many at once).
    pub residual_sq_nt2: f64,
    pub sensors_used: usize,
}

impl Fitted {
    /// RMS misfit per component, nT.
    pub fn residual_nt(&self) -> f64 {
        self.residual_sq_nt2.sqrt()
    }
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
    #[inline(always)]
    pub fn fit(&self, b_nt: &[[f64; 3]; N_SENSORS], mask: usize) -> Option<Fitted> {
        let pr = self.projectors.get(mask)?.as_ref()?;
        let mut u = [0.0; COMPONENTS];
        for (k, b) in b_nt.iter().enumerate() {
            // Unused sensors' readings may be NaN: skipped, not multiplied by zero.
            if mask & (1 << k) == 0 {
                continue;
            }
            for (a, z) in b.iter().enumerate() {
                for (u, p) in u.iter_mut().zip(&pr.columns[3 * k + a]) {
                    *u += p * z;
                }
            }
        }
        let r2: f64 = u[UNKNOWNS..].iter().map(|v| v * v).sum();
        Some(Fitted {
            centre_nt: Vector3::new(u[0], u[1], u[2]),
            gradient: [u[3], u[4], u[5], u[6], u[7]],
            residual_sq_nt2: r2 * pr.per_component,
            sensors_used: pr.used,
        })
    }
}

fn projector(offsets: &[Vector3<f64>; N_SENSORS], mask: usize) -> Option<Projector> {
    let used = (0..N_SENSORS).filter(|k| mask & (1 << k) != 0).count();
    if 3 * used < UNKNOWNS {
        return None;
    }
    let mut d = SMatrix::<f64, COMPONENTS, UNKNOWNS>::zeros();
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
    let dd = DMatrix::from_column_slice(COMPONENTS, UNKNOWNS, d.as_slice());
    let normal = dd.tr_mul(&dd);
    // A rank-deficient subset (e.g. collinear sensors) does not determine G.
    let svd = normal.clone().svd(false, false);
    let (max, min) = svd.singular_values.iter().fold((0.0f64, f64::INFINITY), |(a, b), &s| (a.max(s), b.min(s)));
    if min.is_nan() || min <= 1e-10 * max {
        return None;
    }
    let pinv = normal.try_inverse()? * dd.transpose();
    // I − D P projects onto the residual space (restricted to the used
    // components); its eigenvectors of eigenvalue 1 are the basis.
    let mut complement = DMatrix::<f64>::identity(COMPONENTS, COMPONENTS) - &dd * &pinv;
    for i in 0..COMPONENTS {
        if mask & (1 << (i / 3)) == 0 {
            complement.row_mut(i).fill(0.0);
            complement.column_mut(i).fill(0.0);
        }
    }
    let eigen = complement.symmetric_eigen();
    let mut p = SMatrix::<f64, COMPONENTS, COMPONENTS>::zeros();
    p.fixed_rows_mut::<UNKNOWNS>(0)
        .copy_from(&SMatrix::<f64, UNKNOWNS, COMPONENTS>::from_column_slice(pinv.as_slice()));
    let mut row = UNKNOWNS;
    for (j, &value) in eigen.eigenvalues.iter().enumerate() {
        if value > 0.5 {
            p.row_mut(row).copy_from(&eigen.eigenvectors.column(j).transpose());
            row += 1;
        }
    }
    debug_assert_eq!(row - UNKNOWNS, 3 * used - UNKNOWNS, "residual space of 3·used − 8 dimensions");
    let columns = std::array::from_fn(|i| std::array::from_fn(|j| p[(j, i)]));
    Some(Projector { columns, used, per_component: 1.0 / (3 * used) as f64 })
}

#[cfg(test)]
mod tests {
    use super::*;
    use magpipe_physics::dipole;
    use magpipe_physics::tensor_invariants::tensor;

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
            assert!(f.residual_nt() < 1e-8);
        }
        assert!(fit.fit(&b, 0b0011).is_none(), "two sensors cannot determine eight unknowns");
    }

    #[test]
    fn the_residual_is_the_misfit_of_the_fitted_model() {
        // A curved (dipole) field leaves a misfit; computed here directly
        // from B₀ + G r_k − B_k at each used sensor.
        let pos = cross().map(|p| p + Vector3::new(0.03, 0.01, -0.02));
        let fit = TensorFit::new(&pos);
        let src = Vector3::new(0.9, -0.4, 0.6);
        let m = Vector3::new(20.0, -40.0, 60.0);
        let mut b = pos.map(|p| <[f64; 3]>::from(dipole::field_nt(&(p - src), &m)));
        for mask in [0b1111, 0b0111, 0b1011, 0b1101, 0b1110] {
            // An unused sensor's reading must not matter, even NaN.
            for (k, bk) in b.iter_mut().enumerate() {
                if mask & (1 << k) == 0 {
                    *bk = [f64::NAN; 3];
                }
            }
            let f = fit.fit(&b, mask).expect("determined");
            let g = tensor(&f.gradient);
            let (mut sq, mut n) = (0.0, 0);
            for k in (0..N_SENSORS).filter(|k| mask & (1 << k) != 0) {
                sq += (f.centre_nt + g * fit.offsets_m[k] - Vector3::from(b[k])).norm_squared();
                n += 3;
            }
            let want = (sq / n as f64).sqrt();
            assert!(want > 1.0, "the test field must be curved across the array: {want}");
            assert!((f.residual_nt() - want).abs() < 1e-9 * want, "{mask:b}: {} vs {want}", f.residual_nt());
            b = pos.map(|p| <[f64; 3]>::from(dipole::field_nt(&(p - src), &m)));
        }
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
