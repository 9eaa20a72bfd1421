//! The bench estimate of one sensor's pose (docs/method.md §6, eqs. 14–16): all
//! bench positions combined, the state of eq. (15) or a variant of it,
//! estimability `η = 1 − σ⁺/σ⁻`, and the automatic decomposition that drops
//! poorly estimable parameters and re-estimates.
//!
//! Variants (the unused parameters held at their a-priori values):
//!
//! * `3` — rotation `α` only;
//! * `6` — rotation and displacement;
//! * `9` — displacement and cross-angles `β`; the rotation is not fitted
//!   separately: the antisymmetric part of `E(β)` carries it, to first order
//!   (so a rotation of a few degrees leaves an `O(α²)` model error);
//! * `12` — all of eq. (15), first order. `α` and the antisymmetric part of
//!   `β` then describe the same motion and only their sums are observed;
//!   each alone has `η ≈ 0.3–0.6` with equal priors, and the decomposition
//!   drops one of each redundant triple's surplus (preferring cross-angles),
//!   leaving 9 parameters, or 7 when the bench field has no vertical
//!   component at the sensors (the paper's final state dimension);
//! * `6+sweep` — rotation and displacement, with the sweep's rotation
//!   ([`crate::sweep`]) as a further measurement of `α`.
//!
//! The uncertainty of the bench geometry (stage 2) is carried into each
//! pose's covariance as a *consider* term: `P += G P_bench Gᵀ`,
//! `G = −(JᵀJ + P₀⁻¹)⁻¹ Jᵀ J_bench`, and the fit's own part is scaled only
//! by the misfit that term does not explain (docs/method.md eq. 16b).

use magpipe_base_locator::geometry::Geometry;
use magpipe_base_locator::joint::JointFit;
use magpipe_base_locator::reduction::CalibratedStop;
use magpipe_physics::least_squares::{self, Fit, LsqError, Options, ParamSpec, numeric_jacobian, whitener};
use magpipe_physics::pose::RelativePose;
use magpipe_schemas::calibration::POSE_PARAMS;
use magpipe_schemas::instrument::ToleranceSpec;
use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

use crate::sweep::SweepRotation;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    V3,
    V6,
    V9,
    V12,
    V6Sweep,
}

impl Variant {
    pub const ALL: [Variant; 5] = [Variant::V3, Variant::V6, Variant::V9, Variant::V12, Variant::V6Sweep];

    pub fn name(self) -> &'static str {
        match self {
            Variant::V3 => "3",
            Variant::V6 => "6",
            Variant::V9 => "9",
            Variant::V12 => "12",
            Variant::V6Sweep => "6+sweep",
        }
    }

    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|v| v.name() == s)
    }

    /// Which of the 12 parameters of eq. (15) are in the state.
    fn free(self) -> [bool; 12] {
        let (rot, disp, cross) = match self {
            Variant::V3 => (true, false, false),
            Variant::V6 | Variant::V6Sweep => (true, true, false),
            Variant::V9 => (false, true, true),
            Variant::V12 => (true, true, true),
        };
        std::array::from_fn(|i| match i {
            0..=2 => rot,
            3..=5 => disp,
            _ => cross,
        })
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct PoseConfig {
    /// A-priori σ of rotation angles and cross-angles, rad (the paper: 0.1).
    pub angle_sigma_rad: f64,
    pub displacement_sigma_m: f64,
    /// Parameters with `η` below this are dropped (docs/method.md eq. 16).
    pub estimability_threshold: f64,
    /// Parameters whose σ exceeds their type's tolerance are dropped too
    /// (docs/method.md eq. 16a).
    pub tolerance: ToleranceSpec,
}

impl Default for PoseConfig {
    fn default() -> Self {
        Self {
            angle_sigma_rad: 0.1,
            displacement_sigma_m: 0.05,
            estimability_threshold: 0.7,
            tolerance: ToleranceSpec::default(),
        }
    }
}

impl PoseConfig {
    /// The defaults with `inst`'s tolerances.
    pub fn for_instrument(inst: &magpipe_schemas::instrument::Instrument) -> Self {
        Self { tolerance: inst.tolerance, ..Self::default() }
    }

    /// The tolerance of parameter `i` of eq. (15).
    pub fn tolerance_of(&self, i: usize) -> f64 {
        match i {
            0..=2 => self.tolerance.rotation_rad,
            3..=5 => self.tolerance.displacement_m,
            _ => self.tolerance.cross_angle_rad,
        }
    }
}

/// A parameter the decomposition held at its a-priori value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dropped {
    /// Index into eq. (15)'s 12 parameters.
    pub index: usize,
    /// Its `η` when it was dropped.
    pub eta: f64,
    /// Dropped for its σ (σ, tolerance), not for its `η`.
    pub above_tolerance: Option<(f64, f64)>,
}

/// One stop of one sensor: which whole-turn stop it is and the sensor's
/// calibrated source field.
#[derive(Debug, Clone)]
pub struct SensorStop<'a> {
    pub joint_stop: usize,
    pub stop: &'a CalibratedStop,
}

/// A fitted pose.
#[derive(Debug, Clone)]
pub struct PoseFit {
    pub variant: Variant,
    pub fit: Fit,
    /// `fit.covariance` (scaled by `unexplained_misfit`, not by the fit's
    /// own χ²/dof) plus the bench geometry's consider term.
    pub covariance: DMatrix<f64>,
    /// χ² over the χ² the noise and the bench's uncertainty lead one to
    /// expect, at least 1: what the pose model leaves unexplained.
    pub unexplained_misfit: f64,
    pub specs: Vec<ParamSpec>,
    /// Dropped by the decomposition, in order.
    pub dropped: Vec<Dropped>,
    pub nominal_position_m: Vector3<f64>,
}

impl PoseFit {
    pub fn pose(&self) -> RelativePose {
        pose_of(&self.fit.x)
    }

    pub fn sigma(&self, i: usize) -> f64 {
        self.covariance[(i, i)].max(0.0).sqrt()
    }

    /// `M` of `C = M B` as this variant models it: first order with
    /// cross-angles (variants 9 and 12, as fitted and as `correct` applies
    /// them), the exact rotation otherwise.
    pub fn reading_matrix(&self) -> Matrix3<f64> {
        let pose = self.pose();
        match self.variant {
            Variant::V9 | Variant::V12 => {
                Matrix3::identity() + pose.cross_matrix() - magpipe_physics::rotation::skew(&pose.rotation_rad)
            }
            _ => pose.reading_matrix(true),
        }
    }

    pub fn position_m(&self) -> Vector3<f64> {
        self.nominal_position_m + self.pose().displacement_m
    }
}

fn pose_of(x: &DVector<f64>) -> RelativePose {
    RelativePose {
        rotation_rad: Vector3::new(x[0], x[1], x[2]),
        displacement_m: Vector3::new(x[3], x[4], x[5]),
        cross_angles_rad: std::array::from_fn(|k| x[6 + k]),
    }
}

/// [`SensorProblem::information`].
struct Information {
    own: DMatrix<f64>,
    extra: DMatrix<f64>,
    expected_chi2: f64,
}

/// The problem of one sensor; fits any variant.
pub struct SensorProblem<'a> {
    pub joint: &'a JointFit,
    pub stops: Vec<SensorStop<'a>>,
    /// Nominal position, platform frame, m.
    pub nominal_position_m: Vector3<f64>,
    pub sweep: Option<&'a SweepRotation>,
    pub cfg: PoseConfig,
}

impl SensorProblem<'_> {
    /// Whitened residuals for pose state `x` and bench state `bench`.
    ///
    /// Variants with cross-angles use the first-order model
    /// `C = (I + E(β) − [α]×) B` of the paper's linearised filter, so a
    /// rotation and the antisymmetric part of `β` are exactly the same
    /// motion (second-order terms would pretend to tell them apart); the
    /// others use the exact rotation.
    fn residuals(&self, x: &DVector<f64>, bench: &DVector<f64>, variant: Variant) -> DVector<f64> {
        let with_sweep = variant == Variant::V6Sweep;
        let g = Geometry::from_state(bench, &self.joint.basis, &self.joint.nominal);
        let pose = pose_of(x);
        let m = match variant {
            Variant::V9 | Variant::V12 => {
                Matrix3::identity() + pose.cross_matrix() - magpipe_physics::rotation::skew(&pose.rotation_rad)
            }
            _ => pose.reading_matrix(true),
        };
        let p = self.nominal_position_m + pose.displacement_m;
        let n = 3 * self.stops.len() + if with_sweep { 3 } else { 0 };
        let mut r = DVector::zeros(n);
        for (k, s) in self.stops.iter().enumerate() {
            let psi = self.joint.psi_rad(bench, s.joint_stop);
            let pred = m * g.source_field(psi, self.joint.dt_s(s.joint_stop), &p);
            r.rows_mut(3 * k, 3).copy_from(&(whitener(&s.stop.slope_cov) * (pred - s.stop.slope)));
        }
        if with_sweep && let Some(sw) = self.sweep {
            let a = Vector3::new(x[0], x[1], x[2]);
            r.rows_mut(n - 3, 3).copy_from(&(whitener(&sw.covariance) * (a - sw.alpha_rad)));
        }
        r
    }

    fn specs(&self, variant: Variant) -> Vec<ParamSpec> {
        // The nominal position seen in the platform frame (the base sensor's
        // calibrated axes, turned by R_tt_base from the turntable's).
        let g = self.joint.geometry();
        let pb = g.base_position_m;
        let seen = pb + g.r_tt_base.inverse() * (self.nominal_position_m - pb);
        let d0 = seen - self.nominal_position_m;
        let free = variant.free();
        POSE_PARAMS
            .iter()
            .enumerate()
            .map(|(i, name)| {
                let (prior, sigma, step) = match i {
                    3..=5 => (d0[i - 3], self.cfg.displacement_sigma_m, 1e-6),
                    _ => (0.0, self.cfg.angle_sigma_rad, 1e-7),
                };
                let s = ParamSpec::new(*name, prior, sigma, step);
                if free[i] { s } else { s.fixed() }
            })
            .collect()
    }

    fn fit_specs(&self, variant: Variant, specs: &[ParamSpec]) -> Result<Fit, LsqError> {
        let bench = &self.joint.fit.x;
        let model = |x: &DVector<f64>| self.residuals(x, bench, variant);
        least_squares::fit(&model, specs, Options { inflate_with_misfit: true, ..Options::default() })
    }

    /// Fits `variant` without decomposition.
    pub fn fit(&self, variant: Variant) -> Result<PoseFit, LsqError> {
        let specs = self.specs(variant);
        let fit = self.fit_specs(variant, &specs)?;
        Ok(self.finish(variant, fit, specs, Vec::new()))
    }

    /// Fits `variant`, then drops the least estimable parameter while any is
    /// below the threshold, re-estimating each time (docs/method.md eq. 16);
    /// then every parameter whose σ exceeds its tolerance at once, and
    /// re-estimates once (eq. 16a): dropped one by one, each would leave a
    /// misfit that inflates the σ of the rest, and the cascade would drop
    /// what the bench does see.
    pub fn fit_decomposed(&self, variant: Variant) -> Result<PoseFit, LsqError> {
        let mut specs = self.specs(variant);
        let mut dropped = Vec::new();
        let fit = loop {
            let fit = self.fit_specs(variant, &specs)?;
            // Prefer dropping a cross-angle over a rotation angle in a near
            // tie: in variant 12 they are the redundant pairs.
            let worst = (0..12)
                .filter_map(|i| fit.estimability[i].map(|e| (i, e)))
                .filter(|&(_, e)| e < self.cfg.estimability_threshold)
                .min_by(|a, b| {
                    let key = |(i, e): (usize, f64)| e + if i < 3 { 0.05 } else { 0.0 };
                    key(*a).total_cmp(&key(*b))
                });
            let Some((i, eta)) = worst else { break fit };
            specs[i] = specs[i].clone().fixed();
            dropped.push(Dropped { index: i, eta, above_tolerance: None });
        };
        // σ as reported: the bench geometry's uncertainty included.
        let (covariance, _) = self.consider(variant, &fit, &specs);
        let mut beyond: Vec<(usize, f64, f64)> = (0..12)
            .filter(|&i| specs[i].free)
            .map(|i| (i, covariance[(i, i)].max(0.0).sqrt(), self.cfg.tolerance_of(i)))
            .filter(|&(_, sigma, tol)| sigma > tol)
            .collect();
        if beyond.is_empty() {
            return Ok(self.finish(variant, fit, specs, dropped));
        }
        beyond.sort_by(|a, b| (b.1 / b.2).total_cmp(&(a.1 / a.2)));
        for (i, sigma, tol) in beyond {
            specs[i] = specs[i].clone().fixed();
            let eta = fit.estimability[i].unwrap_or(f64::NAN);
            dropped.push(Dropped { index: i, eta, above_tolerance: Some((sigma, tol)) });
        }
        let fit = self.fit_specs(variant, &specs)?;
        Ok(self.finish(variant, fit, specs, dropped))
    }

    fn finish(&self, variant: Variant, fit: Fit, specs: Vec<ParamSpec>, dropped: Vec<Dropped>) -> PoseFit {
        let (covariance, unexplained_misfit) = self.consider(variant, &fit, &specs);
        PoseFit {
            variant,
            fit,
            covariance,
            unexplained_misfit,
            specs,
            dropped,
            nominal_position_m: self.nominal_position_m,
        }
    }

    /// `P + G P_bench Gᵀ`, `P` scaled by the misfit the bench's own
    /// uncertainty does not explain (docs/method.md eq. 16b), and that scale.
    ///
    /// The residuals are whitened by the slopes' noise alone, but the bench
    /// state they are predicted from is uncertain too: scaling `P` by χ²/dof
    /// would count the bench's uncertainty twice, here and in the consider
    /// term.
    fn consider(&self, variant: Variant, fit: &Fit, specs: &[ParamSpec]) -> (DMatrix<f64>, f64) {
        let info = self.information(variant, specs, &fit.x, &self.joint.fit.x, self.joint.covariance());
        let unexplained = (fit.chi2 / info.expected_chi2).max(1.0);
        (fit.covariance.clone() * (unexplained / fit.misfit_scale) + info.extra, unexplained)
    }

    /// At pose `x` and bench state `bench` (covariance `bench_cov`): the
    /// pose covariance from this sensor's data and priors alone,
    /// `(JᵀJ + P₀⁻¹)⁻¹`, the consider term `G P_bench Gᵀ`, both over all 12
    /// parameters, and the χ² to expect.
    fn information(
        &self,
        variant: Variant,
        specs: &[ParamSpec],
        x: &DVector<f64>,
        bench: &DVector<f64>,
        bench_cov: &DMatrix<f64>,
    ) -> Information {
        let free: Vec<usize> = (0..12).filter(|&i| specs[i].free).collect();
        let rows = self.residuals(x, bench, variant).len();
        let steps: Vec<f64> = specs.iter().map(|s| if s.free { s.step } else { 0.0 }).collect();
        let jp = numeric_jacobian(&|x| self.residuals(x, bench, variant), x, &steps, rows).select_columns(&free);
        let bench_steps: Vec<f64> = self.joint.params.iter().map(|p| if p.free { p.step } else { 0.0 }).collect();
        let jb = numeric_jacobian(&|b| self.residuals(x, b, variant), bench, &bench_steps, rows);
        let mut info = jp.tr_mul(&jp);
        for (a, &i) in free.iter().enumerate() {
            info[(a, a)] += 1.0 / specs[i].prior_sigma.powi(2);
        }
        let (mut own, mut extra) = (DMatrix::zeros(12, 12), DMatrix::zeros(12, 12));
        let mut expected_chi2 = rows.saturating_sub(free.len()).max(1) as f64;
        if let Some(inv) = info.try_inverse() {
            let g = -(&inv * jp.transpose() * &jb);
            let e = &g * bench_cov * g.transpose();
            for (a, &i) in free.iter().enumerate() {
                for (b, &k) in free.iter().enumerate() {
                    own[(i, k)] = inv[(a, b)];
                    extra[(i, k)] = e[(a, b)];
                }
            }
            // Eq. (16b): E[χ²] = tr((I − H)(I + J_b P_bench J_bᵀ)).
            let residual_maker = DMatrix::identity(rows, rows) - &jp * inv * jp.transpose();
            let bench_part = &jb * bench_cov * jb.transpose();
            expected_chi2 = (residual_maker.trace() + (residual_maker * bench_part).trace()).max(1.0);
        }
        Information { own, extra, expected_chi2 }
    }

    /// The Cramér–Rao bound of `fit`'s free parameters at the true pose and
    /// bench state, with the bench state's own bound as its uncertainty.
    pub fn cramer_rao(
        &self,
        fit: &PoseFit,
        x_true: &DVector<f64>,
        bench_true: &DVector<f64>,
        bench_crb: &DMatrix<f64>,
    ) -> DMatrix<f64> {
        let info = self.information(fit.variant, &fit.specs, x_true, bench_true, bench_crb);
        info.own + info.extra
    }
}
