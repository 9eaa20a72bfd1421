//! Rotation of each sensor relative to the base from the pre-calibration
//! sweep (docs/method.md §6, **Project**): when the whole array turns in a uniform
//! field, all sensors see the same field vector at every attitude, so after
//! each sensor's scalar calibration `C_i = R_relᵀ C_base` sample by sample.
//! `R_rel` is the orthogonal Procrustes solution of `Σ |C_i − Q C_b|² → min`,
//! `Q = R_relᵀ`, from sums that accumulate in constant memory (of raw
//! readings, or of pre-calibrated ones turned back into raw sums by
//! [`SweepAccumulator::uncalibrated`]; the affine pre-calibration is
//! applied to the sums).

use magpipe_physics::rotation;
use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_schemas::frame::{N_SENSORS, Phase, SensorFrame};
use nalgebra::{Matrix3, Rotation3, Vector3};

use crate::site_gradient::{SweepWindows, Window};

#[derive(Debug, Clone, Default)]
struct PairSums {
    n: f64,
    ref_i: Option<Vector3<f64>>,
    ref_b: Option<Vector3<f64>>,
    yi: Vector3<f64>,
    yb: Vector3<f64>,
    yi_yb: Matrix3<f64>,
    yb_yb: Matrix3<f64>,
    yi_yi: Matrix3<f64>,
}

/// Sums of every sensor paired with the base over the sweep, and its
/// windows of still attitude (for the site gradient, eq. 17b).
#[derive(Debug, Clone)]
pub struct SweepAccumulator {
    base: usize,
    pairs: Vec<PairSums>,
    windows: SweepWindows,
    /// Each window with the field at each sensor minus the base's from the
    /// site gradient, nT: the rotation is then fitted to `C_i = Q (C_b + g_i)`.
    gradient_nt: Option<Vec<(Window, [Vector3<f64>; N_SENSORS])>>,
}

/// The sweep's estimate for one sensor.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepRotation {
    /// `R_platform_sensor`.
    pub rotation: Rotation3<f64>,
    /// Its rotation vector, rad (the pose's `α`).
    pub alpha_rad: Vector3<f64>,
    pub covariance: Matrix3<f64>,
    /// RMS of `C_i − R_relᵀ C_b` per component, nT (√2 σ for noise alone).
    pub residual_rms_nt: f64,
    pub samples: u64,
}

impl SweepAccumulator {
    pub fn new(base: usize) -> Self {
        Self { base, pairs: vec![PairSums::default(); N_SENSORS], windows: SweepWindows::new(base), gradient_nt: None }
    }

    /// The sweep's windows of still attitude, in the axes of the sums (the
    /// readings pushed, or the raw ones after [`SweepAccumulator::uncalibrated`]).
    pub fn windows(&self) -> Vec<Window> {
        self.windows.clone().finish()
    }

    /// The same sums with the site gradient's part of each window's
    /// differences (`gradient_nt[w][k]` for window `w` of
    /// [`SweepAccumulator::windows`], platform frame, nT) taken out of the
    /// rotation fit.
    pub fn with_gradient(&self, gradient_nt: Vec<[Vector3<f64>; N_SENSORS]>) -> Self {
        let paired = self.windows().into_iter().zip(gradient_nt).collect();
        Self { gradient_nt: Some(paired), ..self.clone() }
    }

    /// Takes a frame; only pre-calibration frames with both sensors usable count.
    pub fn push<F: SensorFrame>(&mut self, f: &F) {
        self.windows.push(f);
        if f.phase() != Some(Phase::Precal) || !f.sensor_ok(self.base) {
            return;
        }
        let zb = Vector3::from(f.vector_nt(self.base));
        for (k, p) in self.pairs.iter_mut().enumerate() {
            if k == self.base || !f.sensor_ok(k) {
                continue;
            }
            let zi = Vector3::from(f.vector_nt(k));
            let yi = zi - *p.ref_i.get_or_insert(zi);
            let yb = zb - *p.ref_b.get_or_insert(zb);
            p.n += 1.0;
            p.yi += yi;
            p.yb += yb;
            p.yi_yb += yi * yb.transpose();
            p.yb_yb += yb * yb.transpose();
            p.yi_yi += yi * yi.transpose();
        }
    }

    /// Sums taken on pre-calibrated readings (`C = T Z − X_o`), turned into
    /// the sums of the raw readings they came from (`Z = T⁻¹ (C + X_o)`,
    /// affine, so exactly), for [`SweepAccumulator::solve`], which applies
    /// the corrections itself to carry their uncertainty into the
    /// rotation's covariance. `None` when a correction is singular.
    pub fn uncalibrated(&self, corrections: &[TriangularCorrection]) -> Option<Self> {
        let inverse = |k: usize| corrections.get(k).and_then(|c| c.matrix().try_inverse());
        let ab = inverse(self.base)?;
        let ob = corrections[self.base].offset_nt();
        let mut out = self.clone();
        for (k, p) in out.pairs.iter_mut().enumerate() {
            if k == self.base || p.n == 0.0 {
                continue;
            }
            let ai = inverse(k)?;
            let oi = corrections[k].offset_nt();
            p.ref_i = p.ref_i.map(|r| ai * (r + oi));
            p.ref_b = p.ref_b.map(|r| ab * (r + ob));
            p.yi = ai * p.yi;
            p.yb = ab * p.yb;
            p.yi_yb = ai * p.yi_yb * ab.transpose();
            p.yb_yb = ab * p.yb_yb * ab.transpose();
            p.yi_yi = ai * p.yi_yi * ai.transpose();
        }
        let raw: Vec<(Matrix3<f64>, Vector3<f64>)> = (0..N_SENSORS)
            .map(|k| inverse(k).map_or((Matrix3::identity(), Vector3::zeros()), |a| (a, corrections[k].offset_nt())))
            .collect();
        out.windows.map_means(|k, c| raw[k].0 * (c + raw[k].1));
        Some(out)
    }

    /// Solves sensor `k` given both pre-calibrations and their covariances
    /// (`X1..X9`, offsets in nT), whose uncertainty is carried into the
    /// rotation's covariance; `None` without samples.
    pub fn solve(
        &self,
        k: usize,
        ci: &TriangularCorrection,
        cb: &TriangularCorrection,
        cov_i: &nalgebra::SMatrix<f64, 9, 9>,
        cov_b: &nalgebra::SMatrix<f64, 9, 9>,
    ) -> Option<SweepRotation> {
        let mut r = self.solve_given(k, ci, cb)?;
        // ∂α/∂X by central differences, one pre-calibration parameter at a time.
        for (which, cov) in [(0, cov_i), (1, cov_b)] {
            let mut jac = nalgebra::SMatrix::<f64, 3, 9>::zeros();
            for j in 0..9 {
                let h = if j < 3 { 1e-3 } else { 1e-8 };
                let shifted = |sign: f64| {
                    let (mut a, mut b) = (*ci, *cb);
                    if which == 0 {
                        a.x[j] += sign * h
                    } else {
                        b.x[j] += sign * h
                    }
                    self.solve_given(k, &a, &b).map(|s| s.alpha_rad)
                };
                let (Some(up), Some(down)) = (shifted(1.0), shifted(-1.0)) else { continue };
                jac.set_column(j, &((up - down) / (2.0 * h)));
            }
            r.covariance += jac * cov * jac.transpose();
        }
        Some(r)
    }

    /// For sums of pre-calibrated readings: the RMS per component of
    /// `C_k − M C_b` over the sweep, nT, with `M` a pose's reading matrix
    /// (`C_k = M B`, the base's `C_b = B`), and the same for the best
    /// rotation (what noise and field non-uniformity leave). In a uniform
    /// field a right pose leaves no more than the best; `None` without
    /// samples.
    pub fn agreement_rms_nt(&self, k: usize, m: &Matrix3<f64>) -> Option<(f64, f64)> {
        let id = TriangularCorrection::identity();
        self.agreement_rms_nt_given(k, m, &id, &id)
    }

    /// [`SweepAccumulator::agreement_rms_nt`] for sums of raw readings with
    /// both pre-calibrations applied (and the site gradient's part, when the
    /// sums have it, taken out).
    pub fn agreement_rms_nt_given(
        &self,
        k: usize,
        m: &Matrix3<f64>,
        ci: &TriangularCorrection,
        cb: &TriangularCorrection,
    ) -> Option<(f64, f64)> {
        let best = self.solve_given(k, ci, cb)?;
        let (ii, bb, a, n) = self.second_moments(k, ci, cb);
        let sse = (ii.trace() - 2.0 * (m * a.transpose()).trace() + (m * bb * m.transpose()).trace()).max(0.0);
        Some(((sse / (3.0 * n)).sqrt(), best.residual_rms_nt))
    }

    /// `Σ C_k C_kᵀ`, `Σ C_b C_bᵀ`, `Σ C_k C_bᵀ` and the count, with each
    /// sensor's pre-calibration applied to the sums.
    fn second_moments(
        &self,
        k: usize,
        ci: &TriangularCorrection,
        cb: &TriangularCorrection,
    ) -> (Matrix3<f64>, Matrix3<f64>, Matrix3<f64>, f64) {
        let p = &self.pairs[k];
        let (ti, tb) = (ci.matrix(), cb.matrix());
        // C = T (ref + y) − o = T y + c.
        let c_i = ti * p.ref_i.unwrap_or_default() - ci.offset_nt();
        let c_b = tb * p.ref_b.unwrap_or_default() - cb.offset_nt();
        let (si, sb) = (ti * p.yi, tb * p.yb);
        let cross = |tx: &Matrix3<f64>,
                     ty: &Matrix3<f64>,
                     yxy: &Matrix3<f64>,
                     sx: &Vector3<f64>,
                     sy: &Vector3<f64>,
                     cx: &Vector3<f64>,
                     cy: &Vector3<f64>| {
            tx * yxy * ty.transpose() + sx * cy.transpose() + cx * sy.transpose() + cx * cy.transpose() * p.n
        };
        let mut a = cross(&ti, &tb, &p.yi_yb, &si, &sb, &c_i, &c_b);
        let mut bb = cross(&tb, &tb, &p.yb_yb, &sb, &sb, &c_b, &c_b);
        let ii = cross(&ti, &ti, &p.yi_yi, &si, &si, &c_i, &c_i);
        if let Some(g) = &self.gradient_nt {
            // The base's vector moved to sensor i's place: Σ C_i (C_b + g)ᵀ
            // and Σ (C_b + g)(C_b + g)ᵀ, the gradient's part per window.
            for (w, gw) in g {
                let (wi, wb, n) = (ci.apply(&w.mean_nt[k]), cb.apply(&w.mean_nt[self.base]), w.frames as f64);
                let gk = gw[k];
                a += wi * gk.transpose() * n;
                bb += (wb * gk.transpose() + gk * wb.transpose() + gk * gk.transpose()) * n;
            }
        }
        (ii, bb, a, p.n)
    }

    pub(crate) fn solve_given(
        &self,
        k: usize,
        ci: &TriangularCorrection,
        cb: &TriangularCorrection,
    ) -> Option<SweepRotation> {
        let p = &self.pairs[k];
        if p.n < 3.0 || k == self.base {
            return None;
        }
        let (ii, bb, a, _) = self.second_moments(k, ci, cb);
        let svd = a.svd(true, true);
        let (u, v_t) = (svd.u?, svd.v_t?);
        let d = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, (u * v_t).determinant().signum()));
        let q = u * d * v_t;
        let rotation = Rotation3::from_matrix_unchecked(q.transpose());
        let sse = (ii.trace() + bb.trace() - 2.0 * (q.transpose() * a).trace()).max(0.0);
        let var = sse / (3.0 * p.n - 3.0);
        // Perturbing R = R₀ exp([ψ]×): information Σ [c]×ᵀ[c]× / σ², c = R₀ᵀ C_b.
        let r0 = rotation.matrix();
        let info = r0.transpose() * (Matrix3::identity() * bb.trace() - bb) * r0 / var;
        Some(SweepRotation {
            alpha_rad: rotation::rotation_vector(&rotation),
            rotation,
            covariance: info.try_inverse()?,
            residual_rms_nt: (sse / (3.0 * p.n)).sqrt(),
            samples: p.n as u64,
        })
    }
}
