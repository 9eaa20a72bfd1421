//! Invariants of the magnetic gradient tensor (symmetric, traceless in a
//! source-free region): eigenvalues and Clark's normalised source strength.

use nalgebra::Matrix3;

/// The symmetric, traceless tensor of its five independent components
/// `xx, xy, xz, yy, yz` (`zz = −xx − yy`), the order every stream and fit
/// of magpipe uses.
pub fn tensor(g: &[f64; 5]) -> Matrix3<f64> {
    let [xx, xy, xz, yy, yz] = *g;
    Matrix3::new(xx, xy, xz, xy, yy, yz, xz, yz, -xx - yy)
}

/// Eigenvalues of a symmetric 3×3 matrix, descending (closed form).
pub fn eigenvalues_symmetric(m: &Matrix3<f64>) -> [f64; 3] {
    let p1 = m[(0, 1)].powi(2) + m[(0, 2)].powi(2) + m[(1, 2)].powi(2);
    let q = m.trace() / 3.0;
    let p2 = (m[(0, 0)] - q).powi(2) + (m[(1, 1)] - q).powi(2) + (m[(2, 2)] - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    if p == 0.0 {
        return [q; 3];
    }
    let b = (m - Matrix3::identity() * q) / p;
    let r = (b.determinant() / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    let l1 = q + 2.0 * p * phi.cos();
    let l3 = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
    [l1, 3.0 * q - l1 - l3, l3]
}

/// Clark's normalised source strength `√(−λ₂² − λ₁λ₃)` of a traceless
/// symmetric tensor (eigenvalues descending): for a dipole it falls off as
/// `3K|M|/r⁴`, independent of the moment's direction.
///
/// Only the middle eigenvalue is needed: with `Σλ = 0`, `λ₁λ₃ = e₂ + λ₂²`
/// where `e₂ = −tr(G²)/2`, so `NSS² = −e₂ − 2λ₂²`, and `λ₂` is the middle
/// root of `λ³ + e₂λ − det G = 0`: `2b x` with `x` the middle root of
/// `4x³ − 3x = det G / 2b³`, `b = √(−e₂/3)`; hence `NSS² = −e₂ (1 − 8x²/3)`.
pub fn normalised_source_strength(g: &Matrix3<f64>) -> f64 {
    nss_of_components(&[g[(0, 0)], g[(0, 1)], g[(0, 2)], g[(1, 1)], g[(1, 2)]])
}

/// [`normalised_source_strength`] of the five independent components
/// `xx, xy, xz, yy, yz` (`zz = −xx − yy`), without forming the matrix.
/// NaN in, NaN out.
#[inline(always)]
pub fn nss_of_components(g: &[f64; 5]) -> f64 {
    let [xx, xy, xz, yy, yz] = *g;
    let zz = -xx - yy;
    let minus_e2 = 0.5 * (xx * xx + yy * yy + zz * zz) + (xy * xy + xz * xz + yz * yz);
    let det = xx * (yy * zz - yz * yz) - xy * (xy * zz - yz * xz) + xz * (xy * yz - yy * xz);
    let b2 = minus_e2 / 3.0;
    let r = (det / (2.0 * b2 * b2.sqrt())).clamp(-1.0, 1.0);
    let x = middle_chebyshev_root(r);
    if minus_e2 > 0.0 {
        (minus_e2 * (1.0 - 8.0 / 3.0 * x * x)).max(0.0).sqrt()
    } else if minus_e2 == 0.0 {
        0.0
    } else {
        f64::NAN
    }
}

/// The root of `4x³ − 3x = r` in `[−½, ½]`, i.e. `cos(acos(r)/3 − 2π/3)`,
/// without trigonometry and without a branch. With `x = ∓(½ − δ)`, `δ`
/// solves `6δ² − 4δ³ = 1 − |r|`, which stays well conditioned where two
/// roots merge at `|r| = 1` (the cubic in `x` loses half its digits there).
/// The series start `δ ≈ s (1 + s/3 + 5s²/18)`, `s = √((1 − |r|)/6)`, and two
/// Halley steps reach machine precision on all of `[−1, 1]`.
#[inline(always)]
fn middle_chebyshev_root(r: f64) -> f64 {
    let t = 1.0 - r.abs();
    let s = (t / 6.0).sqrt();
    let mut d = s * (1.0 + s / 3.0 + 5.0 / 18.0 * s * s);
    for _ in 0..2 {
        let g = d * d * (6.0 - 4.0 * d) - t;
        let g1 = 12.0 * d * (1.0 - d);
        let g2 = 12.0 - 24.0 * d;
        // Positive near the root; the floor keeps `t = 0` (δ = 0) at 0/tiny.
        let den = (2.0 * g1 * g1 - g * g2).max(f64::MIN_POSITIVE);
        d -= 2.0 * g * g1 / den;
    }
    (0.5 - d).copysign(-r)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dipole;
    use nalgebra::Vector3;

    #[test]
    fn the_middle_root_is_exact_across_the_range() {
        let near_ends = (1..=16).flat_map(|k| {
            let e = 10f64.powi(-k);
            [1.0 - e, e - 1.0]
        });
        for r in (-1000..=1000).map(|i| i as f64 / 1000.0).chain(near_ends) {
            let want = (r.acos() / 3.0 - 2.0 * std::f64::consts::FRAC_PI_3).cos();
            assert!((middle_chebyshev_root(r) - want).abs() < 1e-14, "{r}");
        }
    }

    #[test]
    fn eigenvalues_and_nss_against_independent_values() {
        let a = Matrix3::new(4.0, 1.0, -2.0, 1.0, -1.0, 0.5, -2.0, 0.5, -3.0);
        let ev = eigenvalues_symmetric(&a);
        let mut want: Vec<f64> = a.symmetric_eigen().eigenvalues.iter().copied().collect();
        want.sort_by(|x, y| y.total_cmp(x));
        for i in 0..3 {
            assert!((ev[i] - want[i]).abs() < 1e-10, "{ev:?} vs {want:?}");
        }
        // The middle-root form agrees with the eigenvalues on arbitrary tensors.
        for g in [
            [3.0, -1.0, 2.0, 0.5, 4.0],
            [0.0, 1.0, 0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0, 1.0, 0.0],
            [-2.0, 0.3, -0.7, 5.0, 1.1],
        ] {
            let t = tensor(&g);
            let [l1, l2, l3] = eigenvalues_symmetric(&t);
            let want = (-l2 * l2 - l1 * l3).max(0.0).sqrt();
            assert!((normalised_source_strength(&t) - want).abs() < 1e-9 * want.max(1.0), "{g:?}");
        }
        assert_eq!(nss_of_components(&[0.0; 5]), 0.0);
        assert!(nss_of_components(&[1.0, f64::NAN, 0.0, 2.0, 0.0]).is_nan(), "NaN must not turn into a value");
        // Dipole: NSS = 3K|M|/r⁴ whatever the moment's direction.
        for m in [Vector3::new(0.0, 0.0, 50.0), Vector3::new(30.0, -40.0, 0.0)] {
            let r = Vector3::new(1.0, 2.0, -2.0);
            let g = dipole::jacobian_position(&r, &m);
            let want = 3.0 * dipole::MU0_OVER_4PI_NT_M3_PER_AM2 * m.norm() / r.norm().powi(4);
            assert!((normalised_source_strength(&g) - want).abs() < 1e-9 * want);
        }
    }
}
