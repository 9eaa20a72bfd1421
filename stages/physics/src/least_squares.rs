//! Dense non-linear least squares with Gaussian priors (Levenberg–Marquardt),
//! for the whole-turn bench fit and the relative pose.
//!
//! The model supplies *whitened* residuals `r(x)` (each measurement residual
//! divided by its standard deviation). A parameter with a prior adds
//! `(x − μ)/σ⁻` to the cost; a parameter without one (`σ⁻ = ∞`) is
//! constrained by the data only. The a-posteriori covariance
//! `P = (JᵀJ + P₀⁻¹)⁻¹` gives each parameter's σ⁺ and its estimability
//! `η = 1 − σ⁺/σ⁻` (docs/method.md §6).

use nalgebra::{DMatrix, DVector};

/// One parameter of a fit.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamSpec {
    pub name: String,
    /// Prior mean (and the start value).
    pub prior: f64,
    /// Prior standard deviation σ⁻; `f64::INFINITY` for none.
    pub prior_sigma: f64,
    /// Held at `prior` when false (not in the state vector).
    pub free: bool,
    /// Step of the central-difference Jacobian (docs/method.md eq. 8).
    pub step: f64,
}

impl ParamSpec {
    pub fn new(name: impl Into<String>, prior: f64, prior_sigma: f64, step: f64) -> Self {
        Self { name: name.into(), prior, prior_sigma, free: true, step }
    }

    pub fn fixed(mut self) -> Self {
        self.free = false;
        self
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Options {
    pub max_iterations: usize,
    /// Stop when no free parameter moves by more than this fraction of its σ⁺.
    pub step_tolerance: f64,
    /// Scale the covariance by `χ²/(n − p)` when that exceeds 1 (the Birge
    /// ratio): when the model does not describe the data to within their
    /// noise, the reported σ grow with the misfit instead of staying at the
    /// noise-only value.
    pub inflate_with_misfit: bool,
}

impl Default for Options {
    fn default() -> Self {
        Self { max_iterations: 100, step_tolerance: 1e-6, inflate_with_misfit: false }
    }
}

/// The result of a fit. Vectors and matrices cover every parameter; fixed
/// ones have σ = 0 and zero covariance rows.
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    pub x: DVector<f64>,
    pub covariance: DMatrix<f64>,
    pub sigma: DVector<f64>,
    /// `η = 1 − σ⁺/σ⁻`; `None` for fixed parameters and those without a prior.
    pub estimability: Vec<Option<f64>>,
    /// Whitened measurement residuals at the solution.
    pub residuals: DVector<f64>,
    /// Sum of squared whitened measurement residuals (priors excluded).
    pub chi2: f64,
    /// Measurements minus free parameters (at least 1).
    pub dof: f64,
    /// The factor the covariance was scaled by (1 unless inflated).
    pub misfit_scale: f64,
    pub iterations: usize,
    pub converged: bool,
}

impl Fit {
    /// `χ² / n`: about 1 when the model and the noise levels are right.
    pub fn chi2_per_measurement(&self) -> f64 {
        self.chi2 / self.residuals.len().max(1) as f64
    }
}

#[derive(Debug, thiserror::Error)]
pub enum LsqError {
    #[error("the model returned a non-finite residual at the start values")]
    NonFiniteStart,
    #[error("the data do not determine {0}: give it a prior or hold it fixed")]
    Undetermined(String),
}

/// `L⁻¹` of the Cholesky factor of a residual's covariance: multiplied
/// into a residual it gives unit, uncorrelated noise. A covariance that is
/// not positive definite is whitened by its diagonal.
pub fn whitener(cov: &nalgebra::Matrix3<f64>) -> nalgebra::Matrix3<f64> {
    cov.cholesky()
        .and_then(|c| c.l().try_inverse())
        .unwrap_or_else(|| nalgebra::Matrix3::from_diagonal(&cov.diagonal().map(|v| 1.0 / v.max(1e-30).sqrt())))
}

/// Central-difference Jacobian of `f` at `x` with per-parameter `steps`
/// (columns for every parameter with a non-zero step).
pub fn numeric_jacobian(
    f: &dyn Fn(&DVector<f64>) -> DVector<f64>,
    x: &DVector<f64>,
    steps: &[f64],
    rows: usize,
) -> DMatrix<f64> {
    let mut j = DMatrix::zeros(rows, x.len());
    let mut xp = x.clone();
    for (c, &h) in steps.iter().enumerate() {
        if h == 0.0 {
            continue;
        }
        xp[c] = x[c] + h;
        let up = f(&xp);
        xp[c] = x[c] - h;
        let down = f(&xp);
        xp[c] = x[c];
        j.set_column(c, &((up - down) / (2.0 * h)));
    }
    j
}

/// Minimises `|r(x)|² + Σ ((x − μ)/σ⁻)²` over the free parameters.
pub fn fit(
    residuals: &dyn Fn(&DVector<f64>) -> DVector<f64>,
    params: &[ParamSpec],
    options: Options,
) -> Result<Fit, LsqError> {
    let n = params.len();
    let free: Vec<usize> = (0..n).filter(|&i| params[i].free).collect();
    let mut x = DVector::from_iterator(n, params.iter().map(|p| p.prior));
    let prior_cost = |x: &DVector<f64>| -> f64 {
        free.iter()
            .filter(|&&i| params[i].prior_sigma.is_finite())
            .map(|&i| ((x[i] - params[i].prior) / params[i].prior_sigma).powi(2))
            .sum()
    };
    let mut r = residuals(&x);
    if r.iter().any(|v| !v.is_finite()) {
        return Err(LsqError::NonFiniteStart);
    }
    let mut cost = r.norm_squared() + prior_cost(&x);
    let steps: Vec<f64> = params.iter().map(|p| if p.free { p.step } else { 0.0 }).collect();
    let mut lambda = 1e-6;
    let mut converged = false;
    let mut iterations = 0;
    for it in 0..options.max_iterations {
        iterations = it + 1;
        let j_full = numeric_jacobian(residuals, &x, &steps, r.len());
        let j = j_full.select_columns(&free);
        let mut normal = j.tr_mul(&j);
        let mut grad = j.tr_mul(&r);
        for (a, &i) in free.iter().enumerate() {
            let s = params[i].prior_sigma;
            if s.is_finite() {
                normal[(a, a)] += 1.0 / (s * s);
                grad[a] += (x[i] - params[i].prior) / (s * s);
            }
        }
        let mut accepted = None;
        for _ in 0..30 {
            let mut damped = normal.clone();
            for a in 0..free.len() {
                damped[(a, a)] += lambda * normal[(a, a)].max(1e-300);
            }
            let Some(chol) = damped.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let delta = chol.solve(&(-&grad));
            let mut trial = x.clone();
            for (a, &i) in free.iter().enumerate() {
                trial[i] += delta[a];
            }
            let r_trial = residuals(&trial);
            let c_trial = r_trial.norm_squared() + prior_cost(&trial);
            if c_trial.is_finite() && c_trial <= cost {
                accepted = Some((trial, r_trial, c_trial, delta));
                lambda = (lambda * 0.1).max(1e-12);
                break;
            }
            lambda *= 10.0;
        }
        let Some((trial, r_trial, c_trial, delta)) = accepted else {
            // No step lowers the cost: at the minimum to machine precision.
            converged = true;
            break;
        };
        let inv_diag = normal.clone().cholesky().map(|c| c.inverse().diagonal());
        let small = match &inv_diag {
            Some(d) => delta.iter().zip(d.iter()).all(|(dx, v)| dx.abs() <= options.step_tolerance * v.sqrt()),
            None => false,
        };
        x = trial;
        r = r_trial;
        cost = c_trial;
        if small {
            converged = true;
            break;
        }
    }
    // Covariance at the solution.
    let j = numeric_jacobian(residuals, &x, &steps, r.len()).select_columns(&free);
    let mut normal = j.tr_mul(&j);
    for (a, &i) in free.iter().enumerate() {
        let s = params[i].prior_sigma;
        if s.is_finite() {
            normal[(a, a)] += 1.0 / (s * s);
        }
    }
    let cov_free = normal.clone().cholesky().map(|c| c.inverse()).ok_or_else(|| {
        // Name the parameter with the least information.
        let worst = (0..free.len())
            .min_by(|&a, &b| normal[(a, a)].total_cmp(&normal[(b, b)]))
            .map(|a| params[free[a]].name.clone())
            .unwrap_or_default();
        LsqError::Undetermined(worst)
    })?;
    let chi2 = r.norm_squared();
    let dof = (r.len() as f64 - free.len() as f64).max(1.0);
    let misfit_scale = if options.inflate_with_misfit { (chi2 / dof).max(1.0) } else { 1.0 };
    let mut covariance = DMatrix::zeros(n, n);
    for (a, &i) in free.iter().enumerate() {
        for (b, &k) in free.iter().enumerate() {
            covariance[(i, k)] = cov_free[(a, b)] * misfit_scale;
        }
    }
    let sigma = covariance.diagonal().map(|v| v.max(0.0).sqrt());
    let estimability = (0..n)
        .map(|i| (params[i].free && params[i].prior_sigma.is_finite()).then(|| 1.0 - sigma[i] / params[i].prior_sigma))
        .collect();
    Ok(Fit { chi2, dof, misfit_scale, x, covariance, sigma, estimability, residuals: r, iterations, converged })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_an_exponential_and_its_analytic_covariance() {
        // y = a·exp(−b t), noise-free data: the fit is exact, and the
        // covariance equals (JᵀJ)⁻¹ from the analytic Jacobian.
        let (a, b, sigma) = (3.0, 0.7, 0.01);
        let t: Vec<f64> = (0..20).map(|k| k as f64 * 0.2).collect();
        let y: Vec<f64> = t.iter().map(|t| a * (-b * t).exp()).collect();
        let model = |x: &DVector<f64>| {
            DVector::from_iterator(t.len(), t.iter().zip(&y).map(|(t, y)| (x[0] * (-x[1] * t).exp() - y) / sigma))
        };
        let params = [
            ParamSpec::new("a", 1.0, f64::INFINITY, 1e-6),
            ParamSpec::new("b", 0.1, f64::INFINITY, 1e-6),
            ParamSpec::new("unused", 5.0, 2.0, 1e-6),
        ];
        let f = fit(&model, &params, Options::default()).unwrap();
        assert!(f.converged);
        assert!((f.x[0] - a).abs() < 1e-9 && (f.x[1] - b).abs() < 1e-9, "{}", f.x);
        let mut jtj = nalgebra::Matrix2::zeros();
        for t in &t {
            let g = nalgebra::Vector2::new((-b * t).exp(), -a * t * (-b * t).exp()) / sigma;
            jtj += g * g.transpose();
        }
        let cov = jtj.try_inverse().unwrap();
        assert!((f.covariance[(0, 0)] - cov[(0, 0)]).abs() < 1e-6 * cov[(0, 0)]);
        assert!((f.covariance[(0, 1)] - cov[(0, 1)]).abs() < 1e-6 * cov[(0, 1)].abs());
        // A parameter the data do not touch keeps its prior: η = 0.
        assert!((f.x[2] - 5.0).abs() < 1e-12 && f.estimability[2].unwrap().abs() < 1e-9);
        assert!(f.estimability[0].is_none());
    }

    #[test]
    fn an_undetermined_parameter_is_named() {
        let model = |x: &DVector<f64>| DVector::from_vec(vec![x[0] + x[1] - 1.0]);
        let params = [ParamSpec::new("p", 0.0, f64::INFINITY, 1e-6), ParamSpec::new("q", 0.0, f64::INFINITY, 1e-6)];
        let e = fit(&model, &params, Options::default()).unwrap_err();
        assert!(matches!(e, LsqError::Undetermined(_)), "{e}");
        // A prior on one of them makes both determined.
        let params = [params[0].clone(), ParamSpec::new("q", 0.0, 1.0, 1e-6)];
        assert!(fit(&model, &params, Options::default()).is_ok());
    }
}
