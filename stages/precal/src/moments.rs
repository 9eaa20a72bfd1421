//! Sufficient statistics of the scalar calibration and the exact solution
//! from them.
//!
//! For one sensor, `|C|² = |T Z − X_o|²` is a quadratic form in the raw
//! reading `Z`: `f(Z) = Zᵀ M Z + bᵀ Z + c` with `M = TᵀT`, `b = −2 TᵀX_o`,
//! `c = |X_o|²`, i.e. `f = φ(X)ᵀ m(Z)` for the ten monomials
//! `m = (Z1², Z2², Z3², 2Z1Z2, 2Z1Z3, 2Z2Z3, Z1, Z2, Z3, 1)`. So the exact
//! squared-magnitude misfit of *any* parameter vector `X` follows from three
//! sums that grow frame by frame in constant memory:
//!
//! ```text
//! Σ_k (f(Z_k) − T_k²)² = φᵀ S φ − 2 φᵀ s + Σ T⁴,   S = Σ m mᵀ,   s = Σ m T²
//! ```
//!
//! The paper's linearised normal equations (6)–(7) are a linear map of the
//! same sums, and so is the Gauss–Newton normal matrix of the exact
//! non-linear problem, `Dᵀ S D` with `D = ∂φ/∂X`. Everything is computed in
//! units of a reference magnitude `s0` so the sums stay near 1.

use magpipe_physics::sensor_model::TriangularCorrection;
use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

pub type Vector9 = SVector<f64, 9>;
pub type Matrix9 = SMatrix<f64, 9, 9>;
type Vector10 = SVector<f64, 10>;
type Matrix10 = SMatrix<f64, 10, 10>;

/// The running sums of one sensor.
#[derive(Debug, Clone, PartialEq)]
pub struct Moments {
    /// Unit of `Z` and `T` inside the sums, nT.
    pub scale_nt: f64,
    pub frames: u64,
    s: Matrix10,
    s_t2: Vector10,
    t4: f64,
}

fn monomials(z: &Vector3<f64>) -> Vector10 {
    Vector10::from([
        z.x * z.x,
        z.y * z.y,
        z.z * z.z,
        2.0 * z.x * z.y,
        2.0 * z.x * z.z,
        2.0 * z.y * z.z,
        z.x,
        z.y,
        z.z,
        1.0,
    ])
}

/// `T = I − U` and `X_o` of docs/method.md eq. (5) from `X` (scaled units).
fn split(x: &Vector9) -> (Matrix3<f64>, Vector3<f64>) {
    let c = TriangularCorrection { x: (*x).into() };
    (c.matrix(), c.offset_nt())
}

fn pack(m: &Matrix3<f64>, b: &Vector3<f64>, c: f64) -> Vector10 {
    Vector10::from([m[(0, 0)], m[(1, 1)], m[(2, 2)], m[(0, 1)], m[(0, 2)], m[(1, 2)], b.x, b.y, b.z, c])
}

/// `φ(X)`: the coefficients of `|C|²` in the monomials.
fn phi(x: &Vector9) -> Vector10 {
    let (t, xo) = split(x);
    pack(&(t.transpose() * t), &(-2.0 * t.transpose() * xo), xo.norm_squared())
}

/// `D = ∂φ/∂X`, analytic (10 × 9).
fn phi_jacobian(x: &Vector9) -> SMatrix<f64, 10, 9> {
    let (t, xo) = split(x);
    let mut d = SMatrix::<f64, 10, 9>::zeros();
    for j in 0..9 {
        let mut dt = Matrix3::zeros();
        let mut dxo = Vector3::zeros();
        match j {
            0..=2 => dxo[j] = 1.0,
            3..=5 => dt[(j - 3, j - 3)] = -1.0,
            6 => dt[(0, 1)] = -1.0,
            7 => dt[(0, 2)] = -1.0,
            _ => dt[(1, 2)] = -1.0,
        }
        let dm = dt.transpose() * t + t.transpose() * dt;
        let db = -2.0 * (dt.transpose() * xo + t.transpose() * dxo);
        let dc = 2.0 * xo.dot(&dxo);
        d.set_column(j, &pack(&dm, &db, dc));
    }
    d
}

/// Rows of `H` (eq. 7) as a map of the monomials: `H = 2 L m`.
fn paper_map() -> SMatrix<f64, 9, 10> {
    let mut l = SMatrix::<f64, 9, 10>::zeros();
    // H/2 = (Z1, Z2, Z3, Z1², Z2², Z3², Z1Z2, Z1Z3, Z2Z3).
    for (row, col, w) in [(0, 6, 1.0), (1, 7, 1.0), (2, 8, 1.0), (3, 0, 1.0), (4, 1, 1.0), (5, 2, 1.0)] {
        l[(row, col)] = w;
    }
    for (row, col) in [(6, 3), (7, 4), (8, 5)] {
        l[(row, col)] = 0.5;
    }
    l
}

/// The solution of one solve, scaled units.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    pub x: Vector9,
    /// Gauss–Newton normal matrix `Dᵀ S D` at `x`.
    pub normal: Matrix9,
    /// `Σ (|C|² − T²)²` at `x`.
    pub cost: f64,
    pub iterations: usize,
}

impl Moments {
    pub fn new(scale_nt: f64) -> Self {
        Self { scale_nt, frames: 0, s: Matrix10::zeros(), s_t2: Vector10::zeros(), t4: 0.0 }
    }

    /// Adds one raw reading `z_nt` with reference magnitude `t_nt`.
    pub fn push(&mut self, z_nt: &Vector3<f64>, t_nt: f64) {
        let m = monomials(&(z_nt / self.scale_nt));
        let t2 = (t_nt / self.scale_nt).powi(2);
        // Only the upper triangle; mirrored when read.
        for i in 0..10 {
            for j in i..10 {
                self.s[(i, j)] += m[i] * m[j];
            }
        }
        self.s_t2 += m * t2;
        self.t4 += t2 * t2;
        self.frames += 1;
    }

    pub fn merge(&mut self, other: &Moments) {
        debug_assert_eq!(self.scale_nt, other.scale_nt);
        self.s += other.s;
        self.s_t2 += other.s_t2;
        self.t4 += other.t4;
        self.frames += other.frames;
    }

    fn s_full(&self) -> Matrix10 {
        let mut s = self.s;
        for i in 0..10 {
            for j in 0..i {
                s[(i, j)] = s[(j, i)];
            }
        }
        s
    }

    /// RMS of the reference magnitude, scaled units.
    pub fn t_rms(&self) -> f64 {
        (self.s_t2[9] / self.frames.max(1) as f64).sqrt()
    }

    /// RMS of the readings' magnitude `|Z|`, in the same scaled units.
    pub fn z_rms(&self) -> f64 {
        // Column 9 of Σ m mᵀ is Σ m (its monomial is 1); its first three are Σ z².
        ((self.s[(0, 9)] + self.s[(1, 9)] + self.s[(2, 9)]) / self.frames.max(1) as f64).sqrt()
    }

    /// Mean and covariance of the raw readings `Z`, scaled units: how far
    /// the sweep turned the sensor, and about which axis it did not.
    pub fn reading_spread(&self) -> (Vector3<f64>, Matrix3<f64>) {
        // Column 9 of Σ m mᵀ holds Σ m: Σ zᵢ², Σ 2zᵢzⱼ, Σ zᵢ.
        let n = self.frames.max(1) as f64;
        let c = |i: usize| self.s[(i, 9)] / n;
        let mean = Vector3::new(c(6), c(7), c(8));
        let second =
            Matrix3::new(c(0), c(3) / 2.0, c(4) / 2.0, c(3) / 2.0, c(1), c(5) / 2.0, c(4) / 2.0, c(5) / 2.0, c(2));
        (mean, second - mean * mean.transpose())
    }

    /// The Gauss–Newton normal matrix `Dᵀ S D` at `x` (scaled units).
    pub fn normal_at(&self, x: &Vector9) -> Matrix9 {
        let d = phi_jacobian(x);
        d.transpose() * self.s_full() * d
    }

    /// `Σ (|C(X)|² − T²)²`, exact, scaled units.
    pub fn cost(&self, x: &Vector9) -> f64 {
        let p = phi(x);
        let s = self.s_full();
        (p.dot(&(s * p)) - 2.0 * p.dot(&self.s_t2) + self.t4).max(0.0)
    }

    /// Method.md eqs. (6)–(7): the paper's linearised normal equations,
    /// solved by Cholesky. `None` when they are singular.
    pub fn linearised(&self) -> Option<(Vector9, Matrix9)> {
        let s = self.s_full();
        let l = paper_map();
        let normal = l * s * l.transpose() * 4.0;
        let sum_sq = Vector10::from([1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let rhs = l * (s * sum_sq - self.s_t2) * 2.0;
        let x = normal.cholesky()?.solve(&rhs);
        Some((x, normal))
    }

    /// A start that does not need small errors: the quadric
    /// `ZᵀM′Z + b′ᵀZ = 1` fitted linearly (nine coefficients; the scale is
    /// set by the right-hand side, so a constant reference magnitude is no
    /// degeneracy), its centre `o`, then `M = M′ T̄² / (1 + oᵀM′o)` split by
    /// Cholesky (`M = TᵀT`). Exact for noise-free data; `None` when the
    /// quadric is not an ellipsoid.
    pub fn ellipsoid(&self) -> Option<Vector9> {
        let s = self.s_full();
        let p = s.fixed_view::<9, 9>(0, 0).into_owned().cholesky()?.solve(&s.fixed_view::<9, 1>(0, 9).into_owned());
        let m1 = Matrix3::new(p[0], p[3], p[4], p[3], p[1], p[5], p[4], p[5], p[2]);
        let b1 = Vector3::new(p[6], p[7], p[8]);
        let centre = -(m1.try_inverse()? * b1) / 2.0;
        let k = 1.0 + centre.dot(&(m1 * centre));
        let t = (m1 * (self.t_rms().powi(2) / k)).cholesky()?.l().transpose();
        Some(Vector9::from(TriangularCorrection::from_matrix(&t, &(t * centre)).x))
    }

    /// The exact non-linear least squares `Σ (|C(X)|² − T²)² → min` by
    /// Gauss–Newton from `start`, until no parameter moves by more than
    /// `tolerance` of its own standard error.
    pub fn solve(&self, start: &Vector9, tolerance: f64, max_iterations: usize) -> Option<Solution> {
        let s = self.s_full();
        let mut x = *start;
        let mut cost = self.cost(&x);
        let dof = (self.frames as f64 - 9.0).max(1.0);
        for it in 1..=max_iterations {
            let d = phi_jacobian(&x);
            let normal = d.transpose() * s * d;
            let grad = d.transpose() * (s * phi(&x) - self.s_t2);
            let chol = normal.cholesky()?;
            let step = chol.solve(&(-grad));
            // Step halving guards the first iterations far from the minimum.
            let mut alpha = 1.0;
            let mut accepted = false;
            while alpha > 1e-6 {
                let trial = x + step * alpha;
                let c = self.cost(&trial);
                if c <= cost {
                    x = trial;
                    cost = c;
                    accepted = true;
                    break;
                }
                alpha *= 0.5;
            }
            let var = cost / dof;
            let inv = chol.inverse();
            let small = (0..9).all(|j| (step[j] * alpha).abs() <= tolerance * (var * inv[(j, j)]).sqrt());
            if !accepted || small {
                let d = phi_jacobian(&x);
                return Some(Solution { x, normal: d.transpose() * s * d, cost, iterations: it });
            }
        }
        let d = phi_jacobian(&x);
        Some(Solution { x, normal: d.transpose() * s * d, cost, iterations: max_iterations })
    }
}

/// One still attitude of the sweep for [`reference_shift`]: the mean raw
/// reading, its frames, the reference magnitude and how far it moves, nT.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShiftedWindow {
    pub z_nt: Vector3<f64>,
    pub frames: f64,
    pub reference_nt: f64,
    pub shift_nt: f64,
}

/// docs/method.md eq. (17c): the first-order change of the solution `x`
/// when each window's reference magnitude moves by `shift_nt`,
/// `ΔX = (Σ n JᵀJ)⁻¹ Σ n Jᵀ 2 T δT` with `J = ∂|C|²/∂X` at the window's
/// mean reading (the Gauss–Newton step of the same cost); `None` when the
/// windows do not determine it.
pub fn reference_shift(x: &TriangularCorrection, windows: &[ShiftedWindow]) -> Option<TriangularCorrection> {
    let s0 = windows.iter().map(|w| w.reference_nt.abs()).sum::<f64>() / windows.len().max(1) as f64;
    if s0.is_nan() || s0 <= 0.0 {
        return None;
    }
    let unit = Vector9::from_fn(|j, _| if j < 3 { s0 } else { 1.0 });
    let xs = Vector9::from_fn(|j, _| x.x[j] / unit[j]);
    let d = phi_jacobian(&xs);
    let (mut normal, mut rhs) = (Matrix9::zeros(), Vector9::zeros());
    for w in windows {
        let j = d.transpose() * monomials(&(w.z_nt / s0));
        normal += j * j.transpose() * w.frames;
        rhs += j * (2.0 * w.reference_nt / s0 * w.shift_nt / s0 * w.frames);
    }
    let step = normal.cholesky()?.solve(&rhs);
    Some(TriangularCorrection { x: std::array::from_fn(|j| x.x[j] + step[j] * unit[j]) })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reference_shift_moves_the_solution_as_a_refit_does() {
        // Noise-free readings of a known sensor, in many attitudes; the
        // reference then moves by a pattern that depends on the attitude
        // (as a site gradient's does): the first-order shift must equal
        // the exact re-solution on the shifted reference.
        let truth = Vector9::from([0.02, -0.01, 0.03, 0.01, -0.02, 0.015, 0.004, -0.003, 0.002]);
        let (t, xo) = split(&truth);
        let ti = t.try_inverse().unwrap();
        let mut windows = Vec::new();
        let mut shifted = Moments::new(1.0);
        for k in 0..300 {
            let (a, b) = (k as f64 * 0.61, (k as f64 * 0.37).cos().acos());
            let c = Vector3::new(a.cos() * b.sin(), a.sin() * b.sin(), b.cos());
            let z = ti * (c + xo);
            let dt = 2e-5 * c.z + 1e-5 * c.x * c.y;
            shifted.push(&z, 1.0 + dt);
            windows.push(ShiftedWindow { z_nt: z, frames: 1.0, reference_nt: 1.0, shift_nt: dt });
        }
        let exact = shifted.solve(&truth, 1e-12, 50).unwrap().x;
        let first_order = reference_shift(&TriangularCorrection { x: truth.into() }, &windows).unwrap();
        let moved = Vector9::from(first_order.x) - truth;
        assert!(moved.norm() > 1e-6, "the shift moves the solution: {moved}");
        assert!((Vector9::from(first_order.x) - exact).norm() < 1e-3 * moved.norm(), "{first_order:?} vs {exact}");
    }

    #[test]
    fn cost_from_the_sums_equals_the_direct_sum() {
        let x = Vector9::from([0.01, -0.02, 0.015, 0.02, -0.01, 0.03, 0.005, -0.004, 0.002]);
        let mut m = Moments::new(50_000.0);
        let mut direct = 0.0;
        let (t, xo) = split(&x);
        for k in 0..200 {
            let a = k as f64 * 0.37;
            let z = Vector3::new(a.cos() * 40e3, a.sin() * 30e3, (a * 0.3).cos() * 20e3 + 1000.0);
            let t_nt = 51_000.0 + (k as f64).sin() * 30.0;
            m.push(&z, t_nt);
            let c = t * (z / 50_000.0) - xo;
            direct += (c.norm_squared() - (t_nt / 50_000.0).powi(2)).powi(2);
        }
        assert!((m.cost(&x) - direct).abs() < 1e-9 * direct.max(1e-12), "{} vs {direct}", m.cost(&x));
    }

    #[test]
    fn ellipsoid_start_is_exact_for_noise_free_data_with_large_errors() {
        // Offsets of the size of the field itself: far outside the paper's
        // linearisation, exactly inside the quadric fit.
        let x = Vector9::from([0.6, -0.4, 0.9, 0.2, -0.1, 0.3, 0.05, -0.04, 0.02]);
        let (t, xo) = split(&x);
        let ti = t.try_inverse().unwrap();
        let mut m = Moments::new(1.0);
        for k in 0..500 {
            let (a, b) = (k as f64 * 0.61, k as f64 * 0.37);
            let c = Vector3::new(a.cos() * b.sin(), a.sin() * b.sin(), b.cos());
            m.push(&(ti * (c + xo)), 1.0);
        }
        let e = m.ellipsoid().unwrap();
        assert!((e - x).norm() < 1e-9, "{e} vs {x}");
    }

    #[test]
    fn phi_jacobian_matches_central_differences() {
        let x = Vector9::from([0.01, -0.02, 0.015, 0.02, -0.01, 0.03, 0.005, -0.004, 0.002]);
        let d = phi_jacobian(&x);
        for j in 0..9 {
            let mut e = Vector9::zeros();
            e[j] = 1e-6;
            let num = (phi(&(x + e)) - phi(&(x - e))) / 2e-6;
            assert!((num - d.column(j)).norm() < 1e-8, "column {j}");
        }
    }
}
