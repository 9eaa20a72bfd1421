//! Invariants of the magnetic gradient tensor (symmetric, traceless in a
//! source-free region): eigenvalues and Clark's normalised source strength.

use nalgebra::Matrix3;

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
/// `4x³ − 3x = det G / 2b³`, `b = √(−e₂/3)`.
pub fn normalised_source_strength(g: &Matrix3<f64>) -> f64 {
    nss_of_components(&[g[(0, 0)], g[(0, 1)], g[(0, 2)], g[(1, 1)], g[(1, 2)]])
}

/// [`normalised_source_strength`] of the five independent components
/// `xx, xy, xz, yy, yz` (`zz = −xx − yy`), without forming the matrix.
pub fn nss_of_components(g: &[f64; 5]) -> f64 {
    let [xx, xy, xz, yy, yz] = *g;
    let zz = -xx - yy;
    let e2 = -0.5 * (xx * xx + yy * yy + zz * zz) - (xy * xy + xz * xz + yz * yz);
    if e2 >= 0.0 {
        return 0.0;
    }
    let det = xx * (yy * zz - yz * yz) - xy * (xy * zz - yz * xz) + xz * (xy * yz - yy * xz);
    let b = (-e2 / 3.0).sqrt();
    let r = (det / (2.0 * b * b * b)).clamp(-1.0, 1.0);
    let l2 = 2.0 * b * middle_chebyshev_root(r);
    (-e2 - 2.0 * l2 * l2).max(0.0).sqrt()
}

/// The root of `4x³ − 3x = r` in `[−½, ½]`, i.e. `cos(acos(r)/3 − 2π/3)`.
/// For `|r| ≤ 0.7` Halley's iteration from the series start converges to
/// machine precision in two steps, cheaper than the trigonometric form,
/// which is used nearer `|r| = 1` (where two roots merge).
fn middle_chebyshev_root(r: f64) -> f64 {
    if r.abs() > 0.7 {
        return (r.acos() / 3.0 - 2.0 * std::f64::consts::FRAC_PI_3).cos();
    }
    let mut x = -r / 3.0 - 4.0 * r * r * r / 81.0;
    for _ in 0..2 {
        let f = 4.0 * x * x * x - 3.0 * x - r;
        let d1 = 12.0 * x * x - 3.0;
        x -= 2.0 * f * d1 / (2.0 * d1 * d1 - f * 24.0 * x);
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dipole;
    use nalgebra::Vector3;

    fn tensor(g: &[f64; 5]) -> Matrix3<f64> {
        Matrix3::new(g[0], g[1], g[2], g[1], g[3], g[4], g[2], g[4], -g[0] - g[3])
    }

    #[test]
    fn the_middle_root_is_exact_across_the_range() {
        for r in (-1000..=1000).map(|i| i as f64 / 1000.0) {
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
        // Dipole: NSS = 3K|M|/r⁴ whatever the moment's direction.
        for m in [Vector3::new(0.0, 0.0, 50.0), Vector3::new(30.0, -40.0, 0.0)] {
            let r = Vector3::new(1.0, 2.0, -2.0);
            let g = dipole::jacobian_position(&r, &m);
            let want = 3.0 * dipole::MU0_OVER_4PI_NT_M3_PER_AM2 * m.norm() / r.norm().powi(4);
            assert!((normalised_source_strength(&g) - want).abs() < 1e-9 * want);
        }
    }
}
