//! Potter's square-root Kalman filter with sequential scalar measurements:
//! docs/method.md eqs. (10)–(11).
//!
//! The covariance is carried as a square root `P = S Sᵀ`; each scalar
//! measurement `z = hᵀ x + ρ`, `ρ ~ N(0, σ²)`, updates `x` and `S` in closed
//! form, so `P` stays symmetric and positive by construction.

use nalgebra::{DMatrix, DVector};

#[derive(Debug, Clone, PartialEq)]
pub struct PotterFilter {
    /// State estimate `X`.
    pub x: DVector<f64>,
    /// Square root of the error covariance, `P = S Sᵀ`.
    pub s: DMatrix<f64>,
}

impl PotterFilter {
    /// A filter with prior mean `x0` and independent prior standard
    /// deviations `sigma0` (`S⁻ = diag(σ⁻)`).
    pub fn new(x0: DVector<f64>, sigma0: &DVector<f64>) -> Self {
        Self { s: DMatrix::from_diagonal(sigma0), x: x0 }
    }

    /// Eq. (10) for one scalar measurement `z = hᵀ x + ρ` with noise
    /// variance `sigma2`. Returns the innovation `z − hᵀ X⁻`.
    pub fn update(&mut self, h: &DVector<f64>, z: f64, sigma2: f64) -> f64 {
        // F = S⁻ᵀ h;  K = F / (σ² + FᵀF)
        let f = self.s.tr_mul(h);
        let alpha = sigma2 + f.norm_squared();
        let innovation = z - h.dot(&self.x);
        let k = &f / alpha;
        self.x += &self.s * &k * innovation;
        // S⁺ = S⁻ (I − γ K Fᵀ), γ = 1 / (1 + sqrt(σ² / α)): Potter's closed
        // form of the matrix square root in eq. (10).
        let gamma = 1.0 / (1.0 + (sigma2 / alpha).sqrt());
        let sk = &self.s * &k;
        self.s -= sk * f.transpose() * gamma;
        innovation
    }

    /// Eq. (11): `P = S Sᵀ`.
    pub fn covariance(&self) -> DMatrix<f64> {
        &self.s * self.s.transpose()
    }

    /// Standard deviations, `sqrt(diag P)`.
    pub fn sigma(&self) -> DVector<f64> {
        DVector::from_iterator(self.x.len(), self.s.row_iter().map(|r| r.norm()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequential_updates_equal_the_batch_least_squares_solution() {
        // Independent truth: the information-form solution
        // x = (P0⁻¹ + HᵀH/σ²)⁻¹ (P0⁻¹ x0 + Hᵀz/σ²).
        let x0 = DVector::from_vec(vec![0.1, -0.2, 0.05]);
        let sig0 = DVector::from_vec(vec![1.0, 2.0, 0.5]);
        let h = DMatrix::from_row_slice(
            5,
            3,
            &[1.0, 0.2, 0.0, 0.3, 1.0, -0.5, -0.1, 0.4, 1.0, 2.0, 0.0, 1.0, 0.0, -1.0, 0.3],
        );
        let z = DVector::from_vec(vec![0.9, -1.2, 0.4, 2.5, 0.8]);
        let sigma2 = 0.04;
        let mut f = PotterFilter::new(x0.clone(), &sig0);
        for i in 0..5 {
            f.update(&h.row(i).transpose(), z[i], sigma2);
        }
        let p0_inv = DMatrix::from_diagonal(&sig0.map(|s| 1.0 / (s * s)));
        let info = &p0_inv + h.transpose() * &h / sigma2;
        let p = info.clone().try_inverse().unwrap();
        let x = &p * (&p0_inv * &x0 + h.transpose() * &z / sigma2);
        assert!((&f.x - &x).norm() < 1e-12, "{} vs {}", f.x, x);
        assert!((f.covariance() - &p).norm() < 1e-12);
        assert!((f.sigma() - p.diagonal().map(f64::sqrt)).norm() < 1e-12);
    }
}
