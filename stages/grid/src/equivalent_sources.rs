//! Equivalent sources fitted to the anomaly and the whole tensor
//! (docs/method.md §10, eqs. 25–28).
//!
//! The anomalous field above the ground is a potential field, so a layer of
//! point sources of the magnetic scalar potential below the survey,
//! `V = Σ q_j / |r − r_j|`, reproduces it (eq. 25). Its field
//! `B = −∇V = Σ q_j d/ρ³` and tensor `∂B_a/∂x_b = Σ q_j (δ_ab/ρ³ −
//! 3 d_a d_b/ρ⁵)` (eq. 26, `d = r − r_j`, `ρ = |d|`) are linear in the `q_j`,
//! and the total-field anomaly is the field along the main field's
//! direction `b̂`, `T = b̂·B + c` (eq. 27; `c` a level the sources cannot
//! make). So each sample's anomaly and five tensor components are six
//! linear equations in the same unknowns, weighted by their noise, solved
//! with damping (eq. 28).

use nalgebra::{DMatrix, DVector, Vector3};

/// One averaged stretch of a line: what the fit sees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    /// North, east, down from the survey's origin, m.
    pub position_m: Vector3<f64>,
    pub anomaly_nt: f64,
    /// `nn, ne, nd, ee, ed`, nT/m.
    pub gradient_nt_per_m: [f64; 5],
    /// σ of `anomaly_nt` and of each tensor component.
    pub sigma_anomaly_nt: f64,
    pub sigma_gradient_nt_per_m: [f64; 5],
    /// Which cross-validation fold it is held out in.
    pub fold: usize,
}

/// Rows per point: the anomaly, then the tensor's five components.
const ROWS: usize = 6;

/// The six kernels of one source at `d = r − r_j` (eqs. 26, 27).
#[inline]
fn kernels(d: &Vector3<f64>, b_hat: &Vector3<f64>) -> [f64; ROWS] {
    let r2 = d.norm_squared();
    let inv3 = 1.0 / (r2 * r2.sqrt());
    let inv5 = inv3 / r2;
    let g = |a: usize, b: usize| (if a == b { inv3 } else { 0.0 }) - 3.0 * d[a] * d[b] * inv5;
    [b_hat.dot(d) * inv3, g(0, 0), g(0, 1), g(0, 2), g(1, 1), g(1, 2)]
}

/// A fitted layer: sources, their strengths and the level.
#[derive(Debug, Clone)]
pub struct Layer {
    pub sources_m: Vec<Vector3<f64>>,
    pub strength: DVector<f64>,
    pub level_nt: f64,
    pub b_hat: Vector3<f64>,
}

impl Layer {
    /// The anomaly and the tensor's five components at `r` (eqs. 26, 27).
    pub fn at(&self, r: &Vector3<f64>) -> [f64; ROWS] {
        let mut out = [0.0; ROWS];
        for (s, q) in self.sources_m.iter().zip(self.strength.iter()) {
            let k = kernels(&(r - s), &self.b_hat);
            out.iter_mut().zip(k).for_each(|(o, k)| *o += q * k);
        }
        out[0] += self.level_nt;
        out
    }
}

/// The weighted design of one layer depth: each fold's normal equations,
/// so that a fit without any one fold is a sum (eq. 29).
pub struct Design {
    sources_m: Vec<Vector3<f64>>,
    b_hat: Vector3<f64>,
    /// Per fold: `AᵀWA` and `AᵀWy`.
    normal: Vec<(DMatrix<f64>, DVector<f64>)>,
    /// The anomaly's row of each point, unweighted (for the held-out misfit).
    anomaly_rows: DMatrix<f64>,
}

impl Design {
    /// The design of sources at `sources_m`.
    pub fn new(points: &[Point], sources_m: Vec<Vector3<f64>>, b_hat: Vector3<f64>, folds: usize) -> Self {
        let unknowns = sources_m.len() + 1;
        let mut anomaly_rows = DMatrix::zeros(points.len(), unknowns);
        let mut normal = Vec::with_capacity(folds);
        for fold in 0..folds {
            let members: Vec<usize> = (0..points.len()).filter(|&i| points[i].fold % folds == fold).collect();
            let mut a = DMatrix::zeros(ROWS * members.len(), unknowns);
            let mut y = DVector::zeros(ROWS * members.len());
            for (m, &i) in members.iter().enumerate() {
                let p = &points[i];
                let w =
                    std::iter::once(1.0 / p.sigma_anomaly_nt).chain(p.sigma_gradient_nt_per_m.iter().map(|s| 1.0 / s));
                let data = std::iter::once(p.anomaly_nt).chain(p.gradient_nt_per_m);
                for (k, (w, v)) in w.zip(data).enumerate() {
                    y[ROWS * m + k] = w * v;
                }
                for (j, s) in sources_m.iter().enumerate() {
                    let k = kernels(&(p.position_m - s), &b_hat);
                    anomaly_rows[(i, j)] = k[0];
                    a[(ROWS * m, j)] = k[0] / p.sigma_anomaly_nt;
                    for c in 1..ROWS {
                        a[(ROWS * m + c, j)] = k[c] / p.sigma_gradient_nt_per_m[c - 1];
                    }
                }
                anomaly_rows[(i, unknowns - 1)] = 1.0;
                a[(ROWS * m, unknowns - 1)] = 1.0 / p.sigma_anomaly_nt;
            }
            normal.push((a.tr_mul(&a), a.tr_mul(&y)));
        }
        Self { sources_m, b_hat, normal, anomaly_rows }
    }

    /// The layer fitted without fold `held_out` (`None`: with every point),
    /// damped by `damping` times the mean diagonal (the level undamped).
    pub fn fit(&self, held_out: Option<usize>, damping: f64) -> Option<Layer> {
        let n = self.sources_m.len() + 1;
        let mut m = DMatrix::zeros(n, n);
        let mut rhs = DVector::zeros(n);
        for (f, (nf, bf)) in self.normal.iter().enumerate() {
            if Some(f) != held_out {
                m += nf;
                rhs += bf;
            }
        }
        let scale = (0..n - 1).map(|i| m[(i, i)]).sum::<f64>() / (n - 1) as f64;
        for i in 0..n - 1 {
            m[(i, i)] += damping * scale;
        }
        // The level alone is unconstrained only without anomaly data.
        m[(n - 1, n - 1)] += 1e-12 * scale;
        let x = m.cholesky()?.solve(&rhs);
        Some(Layer {
            sources_m: self.sources_m.clone(),
            strength: x.rows(0, n - 1).into_owned(),
            level_nt: x[n - 1],
            b_hat: self.b_hat,
        })
    }

    /// The held-out points' weighted anomaly misfit, summed over the folds.
    pub fn cross_validation(&self, points: &[Point], damping: f64) -> Option<f64> {
        let mut sum = 0.0;
        for f in 0..self.normal.len() {
            let layer = self.fit(Some(f), damping)?;
            let x = layer.strength.insert_row(layer.sources_m.len(), layer.level_nt);
            for (i, p) in points.iter().enumerate().filter(|(_, p)| p.fold == f) {
                let pred = self.anomaly_rows.row(i).transpose().dot(&x);
                sum += ((p.anomaly_nt - pred) / p.sigma_anomaly_nt).powi(2);
            }
        }
        Some(sum)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The kernels against finite differences of the potential `1/ρ`.
    #[test]
    fn the_field_and_tensor_kernels_are_the_potentials_derivatives() {
        let d = Vector3::new(0.7, -1.3, -2.1);
        let b_hat = Vector3::new(0.3, 0.1, 0.9).normalize();
        let v = |d: &Vector3<f64>| 1.0 / d.norm();
        let h = 1e-4;
        let e = |a: usize| Vector3::ith(a, h);
        // B = −∇V with V = q/ρ: here −∂(1/ρ)/∂x_a = d_a/ρ³.
        let field = |d: &Vector3<f64>| Vector3::from_fn(|a, _| -(v(&(d + e(a))) - v(&(d - e(a)))) / (2.0 * h));
        let k = kernels(&d, &b_hat);
        assert!((k[0] - b_hat.dot(&field(&d))).abs() < 1e-8, "{} {}", k[0], b_hat.dot(&field(&d)));
        let g = |a: usize, b: usize| (field(&(d + e(b)))[a] - field(&(d - e(b)))[a]) / (2.0 * h);
        for (c, (a, b)) in [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2)].into_iter().enumerate() {
            assert!((k[c + 1] - g(a, b)).abs() < 1e-6, "component {a}{b}: {} against {}", k[c + 1], g(a, b));
        }
    }

    /// A dipole 2.5 m below 2 m lines, its exact anomaly and tensor: the
    /// layer chosen by the held-out misfit gives the anomaly between the
    /// lines to 0.05 nT (of 7 nT RMS), and a deeper layer than the source
    /// cannot (measured: 0.050 nT at 2 m, 0.51 nT at 3 m with damping 10⁻³).
    #[test]
    fn a_layer_chosen_by_cross_validation_gives_a_dipole_between_the_lines() {
        let b_hat = Vector3::<f64>::new(0.3066, 0.0658, 0.9496).normalize();
        let m = 5.0 * Vector3::<f64>::new(0.5, 0.1, 0.86);
        let src = Vector3::<f64>::new(8.0, 0.0, 2.5);
        let field = |r: &Vector3<f64>| {
            let x = r - src;
            let rho = x.norm();
            let u = x / rho;
            100.0 * (3.0 * m.dot(&u) * u - m) / rho.powi(3)
        };
        let h = 1e-4;
        let mut points = Vec::new();
        for l in 0..7 {
            for k in 0..33 {
                let r = Vector3::new(k as f64 * 0.5, -6.0 + 2.0 * l as f64, 0.0);
                let g = |a: usize, b: usize| {
                    (field(&(r + Vector3::ith(b, h)))[a] - field(&(r - Vector3::ith(b, h)))[a]) / (2.0 * h)
                };
                points.push(Point {
                    position_m: r,
                    anomaly_nt: b_hat.dot(&field(&r)),
                    gradient_nt_per_m: [g(0, 0), g(0, 1), g(0, 2), g(1, 1), g(1, 2)],
                    sigma_anomaly_nt: 0.1,
                    sigma_gradient_nt_per_m: [0.55; 5],
                    fold: (k / 4 + 2 * l) % 5,
                });
            }
        }
        let between = |layer: &Layer| {
            let (mut e, mut n) = (0.0, 0.0);
            for x in 0..33 {
                for y in 0..25 {
                    let r = Vector3::new(x as f64 * 0.5, -6.0 + y as f64 * 0.5, 0.0);
                    e += (layer.at(&r)[0] - b_hat.dot(&field(&r))).powi(2);
                    n += 1.0;
                }
            }
            (e / n).sqrt()
        };
        let mut best = (f64::INFINITY, f64::NAN);
        let mut deep = f64::NAN;
        for depth in [1.0, 1.5, 2.0, 3.0] {
            let sources =
                (0..33 * 25).map(|k| Vector3::new(-4.0 + (k / 25) as f64, -12.0 + (k % 25) as f64, depth)).collect();
            let d = Design::new(&points, sources, b_hat, 5);
            for damping in [1e-5, 1e-4, 1e-3] {
                let cv = d.cross_validation(&points, damping).unwrap();
                let rms = between(&d.fit(None, damping).unwrap());
                if cv < best.0 {
                    best = (cv, rms);
                }
                if depth == 3.0 && damping == 1e-3 {
                    deep = rms;
                }
            }
        }
        assert!(best.1 < 0.06, "chosen layer: {best:?}");
        assert!(deep > 0.4, "a layer below the source: {deep}");
    }
}
