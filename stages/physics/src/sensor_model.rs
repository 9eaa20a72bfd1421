//! Error models of one 3-axis fluxgate.
//!
//! Two forms appear in the project:
//!
//! * [`Conversion`] — how an instrument turns the sensor's raw output `u` into
//!   field units: `B = K (u − Δ)`, a general 3×3 `K` and an offset `Δ` (both
//!   in nT units of `u`). The passport (factory) values and the true values of
//!   a sensor are both of this form (docs/method.md §7 table: `ΔX..ΔZ`, `Kx..Kzx`,
//!   `K_ab` = row a, column b).
//! * [`TriangularCorrection`] — the nine-parameter pre-calibration of
//!   docs/method.md eq. (5): `δZ = X_o + U Z` with `U` upper triangular, and the
//!   corrected field `C = Z − δZ = (I − U) Z − X_o`.
//!
//! The data a sensor delivers are `Z = K_p (u − Δ_p)` (passport conversion),
//! while the field in the sensor's reference axes is `B = K_t (u − Δ_t)`, so
//! `B = A Z + b` with `A = K_t K_p⁻¹`. A scalar calibration (§4) cannot see a
//! rotation of all three axes, so it recovers only the triangular factor:
//! `A = Q T` (QR, positive diagonal of `T`) and `C = Qᵀ B`. The rotation `Q`
//! joins the sensor's pose ([`crate::pose`]). [`Conversion::triangular_part`]
//! gives that split.

use nalgebra::{Matrix3, Vector3};

/// `B = K (u − Δ)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Conversion {
    pub k: Matrix3<f64>,
    pub offset_nt: Vector3<f64>,
}

impl Conversion {
    pub fn identity() -> Self {
        Self { k: Matrix3::identity(), offset_nt: Vector3::zeros() }
    }

    /// Field from raw output.
    pub fn to_field(&self, u: &Vector3<f64>) -> Vector3<f64> {
        self.k * (u - self.offset_nt)
    }

    /// Raw output from field; `None` when `K` is singular.
    pub fn to_raw(&self, b_nt: &Vector3<f64>) -> Option<Vector3<f64>> {
        self.k.try_inverse().map(|ki| ki * b_nt + self.offset_nt)
    }

    /// For data delivered through `passport`, the triangular correction that
    /// a scalar calibration can recover and the rotation `Q` it leaves:
    /// `self.to_field(u) = Q · correction.apply(passport.to_field(u))`.
    pub fn triangular_part(&self, passport: &Conversion) -> Option<(TriangularCorrection, Matrix3<f64>)> {
        let a = self.k * passport.k.try_inverse()?;
        let b = self.k * (passport.offset_nt - self.offset_nt);
        let (q, t) = qr_positive(&a);
        // C = Qᵀ B = T Z + Qᵀ b, and C = (I − U) Z − X_o.
        let corr = TriangularCorrection::from_matrix(&t, &(-(q.transpose() * b)));
        Some((corr, q))
    }
}

/// QR decomposition with a positive diagonal of the triangular factor: `a = Q R`.
pub fn qr_positive(a: &Matrix3<f64>) -> (Matrix3<f64>, Matrix3<f64>) {
    let qr = a.qr();
    let (mut q, mut r) = (qr.q(), qr.r());
    for i in 0..3 {
        if r[(i, i)] < 0.0 {
            for j in 0..3 {
                r[(i, j)] = -r[(i, j)];
                q[(j, i)] = -q[(j, i)];
            }
        }
    }
    (q, r)
}

/// Method.md eq. (5). Parameter order is the paper's `X1..X9`:
/// offsets `X1..X3` (nT), scale errors `X4..X6`, non-orthogonality
/// `X7 = U₁₂`, `X8 = U₁₃`, `X9 = U₂₃` (dimensionless, ≈ radians):
///
/// ```text
/// δZ1 = X1 + X4·Z1 + X7·Z2 + X8·Z3
/// δZ2 = X2 + X5·Z2 + X9·Z3
/// δZ3 = X3 + X6·Z3
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TriangularCorrection {
    pub x: [f64; 9],
}

impl TriangularCorrection {
    pub fn identity() -> Self {
        Self { x: [0.0; 9] }
    }

    pub fn offset_nt(&self) -> Vector3<f64> {
        Vector3::new(self.x[0], self.x[1], self.x[2])
    }

    /// `U` of `δZ = X_o + U Z`.
    pub fn u(&self) -> Matrix3<f64> {
        let x = &self.x;
        Matrix3::new(x[3], x[6], x[7], 0.0, x[4], x[8], 0.0, 0.0, x[5])
    }

    /// `T = I − U`, so that `C = T Z − X_o`.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::identity() - self.u()
    }

    /// From `T` (upper triangular; its lower part is ignored) and `X_o`.
    pub fn from_matrix(t: &Matrix3<f64>, offset_nt: &Vector3<f64>) -> Self {
        Self {
            x: [
                offset_nt.x,
                offset_nt.y,
                offset_nt.z,
                1.0 - t[(0, 0)],
                1.0 - t[(1, 1)],
                1.0 - t[(2, 2)],
                -t[(0, 1)],
                -t[(0, 2)],
                -t[(1, 2)],
            ],
        }
    }

    /// The corrected field `C = Z − δZ`.
    pub fn apply(&self, z_nt: &Vector3<f64>) -> Vector3<f64> {
        self.matrix() * z_nt - self.offset_nt()
    }

    /// What turns a field corrected by `from` into the same reading
    /// corrected by `to`: `C_to = T_to T_from⁻¹ (C_from + X_from) − X_to`
    /// (upper triangular like both); `None` when `from` is singular.
    pub fn between(from: &Self, to: &Self) -> Option<Self> {
        let m = to.matrix() * from.matrix().try_inverse()?;
        Some(Self::from_matrix(&m, &(to.offset_nt() - m * from.offset_nt())))
    }

    /// The raw reading that corrects to `c_nt`: `Z = T⁻¹ (C + X_o)`.
    pub fn invert(&self, c_nt: &Vector3<f64>) -> Option<Vector3<f64>> {
        self.matrix().try_inverse().map(|ti| ti * (c_nt + self.offset_nt()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn between_two_corrections_is_the_second_after_undoing_the_first() {
        let from = TriangularCorrection { x: [1200.0, -800.0, 300.0, 0.012, -0.03, 0.02, 0.004, -0.002, 0.007] };
        let to = TriangularCorrection { x: [1199.3, -801.1, 300.4, 0.01205, -0.0299, 0.02003, 0.0041, -0.0021, 0.007] };
        let m = TriangularCorrection::between(&from, &to).expect("regular");
        for z in [Vector3::new(17_000.0, 2_300.0, 48_000.0), Vector3::new(-30_000.0, 41_000.0, -5_000.0)] {
            let err = (m.apply(&from.apply(&z)) - to.apply(&z)).norm();
            assert!(err < 1e-8, "{err} nT");
        }
        let same = TriangularCorrection::between(&to, &to).expect("regular");
        assert!(same.x.iter().all(|v| v.abs() < 1e-12), "{:?}", same.x);
    }

    /// Sensor 1 of docs/method.md §7 (offsets in gauss → nT).
    fn paper_s1() -> (Conversion, Conversion) {
        let g = 1e5;
        let passport = Conversion {
            k: Matrix3::new(0.987, -0.0435, -0.0178, 0.0, 0.988, -0.0093, 0.0214, 0.0, 0.906),
            offset_nt: Vector3::new(0.012, 0.021, 0.022) * g,
        };
        let truth = Conversion {
            k: Matrix3::new(0.9857, -0.0446, 0.0036, 0.0, 0.986, -0.0022, 0.0, 0.0, 0.9042),
            offset_nt: Vector3::new(0.0117, 0.0216, 0.0191) * g,
        };
        (passport, truth)
    }

    #[test]
    fn triangular_part_reproduces_the_true_field_up_to_a_rotation() {
        let (passport, truth) = paper_s1();
        let (corr, q) = truth.triangular_part(&passport).expect("invertible");
        assert!((q.transpose() * q - Matrix3::identity()).norm() < 1e-12);
        assert!((q.determinant() - 1.0).abs() < 1e-12);
        for u in [Vector3::new(20e3, -5e3, 44e3), Vector3::new(-30e3, 31e3, 2e3)] {
            let b = truth.to_field(&u);
            let z = passport.to_field(&u);
            let c = corr.apply(&z);
            assert!((q * c - b).norm() < 1e-8, "{} vs {}", q * c, b);
            // |C| = |B|: what the scalar calibration relies on.
            assert!((c.norm() - b.norm()).abs() < 1e-8);
            let z_back = corr.invert(&c).expect("invertible");
            assert!((z_back - z).norm() < 1e-8);
        }
    }

    #[test]
    fn passport_error_is_of_order_1000_nt() {
        // docs/method.md §7: with passport values the error is of order 1000 nT.
        let (passport, truth) = paper_s1();
        let b = Vector3::new(15e3, 2e3, 48e3);
        let u = truth.to_raw(&b).expect("invertible");
        let err = (passport.to_field(&u) - b).norm();
        assert!((200.0..5000.0).contains(&err), "{err}");
    }
}
