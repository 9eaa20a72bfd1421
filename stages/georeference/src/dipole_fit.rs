//! A pass's dipole fitted to what the sensors measured (docs/method.md §9
//! eq. 24): each frame's field at the array centre (the sensors' mean) and
//! each sensor's difference from it, predicted by a dipole at `x_s` of
//! moment `m` seen at the sensors' own positions, over a background of
//! constant field, linear trend along the pass and constant gradient; the
//! misfit weighted by the noise the frames show.
//!
//! Two things this fit does that Euler's equations (eq. 23, its first
//! guess) cannot: the data sit on its left side only, so the tensor's noise
//! does not pull the source towards the track; and the model is what the
//! array measures — the mean of four sensors 0.25 m off the centre is not
//! the field at the centre (its curvature adds 6 % at 2.5 m from a dipole),
//! and any layout is predicted as it is.

use magpipe_physics::dipole;
use magpipe_schemas::{GeoFrame, N_SENSORS};
use nalgebra::{DMatrix, DVector, Matrix3, SMatrix, Vector3};

/// Unknowns: source (3), moment (3), background field (3), its trend along
/// the pass (3), background gradient (5: `nn, ne, nd, ee, ed`).
const UNKNOWNS: usize = 17;
/// Rows per frame: the centre's three, each sensor's difference's three.
pub(crate) const ROWS: usize = 3 + 3 * N_SENSORS;

/// The fit's result.
#[derive(Debug, Clone, PartialEq)]
pub struct DipoleFit {
    pub source_ned_m: Vector3<f64>,
    pub moment_ned_am2: Vector3<f64>,
    /// Of source (0..3) and moment (3..6), m² and A²·m⁴.
    pub cov: SMatrix<f64, 6, 6>,
    /// The sensors' differences the dipole leaves unexplained beyond their
    /// noise, RMS, over the RMS of the differences it explains.
    pub misfit_rel: f64,
    /// Weighted residual sum of squares over its degrees of freedom: near 1
    /// when a dipole explains the pass to its noise.
    pub chi2_per_dof: f64,
}

/// The noise of a series, from second differences (the signal is smooth
/// over three frames): `var(x_{j+1} − 2x_j + x_{j−1}) = 6σ²`.
fn noise_var(series: impl Fn(usize) -> f64, n: usize) -> f64 {
    let d2: f64 = (1..n.saturating_sub(1)).map(|j| (series(j + 1) - 2.0 * series(j) + series(j - 1)).powi(2)).sum();
    (d2 / (6.0 * n.saturating_sub(2).max(1) as f64)).max(f64::MIN_POSITIVE)
}

fn gradient(p: &DVector<f64>) -> Matrix3<f64> {
    crate::tensor(&[p[12], p[13], p[14], p[15], p[16]])
}

/// A pass's frames as the fits see them (eq. 24): each frame's centre (the
/// sensors' mean, less the main field), each sensor's difference from it,
/// the sensors' offsets in NED, the array's position and its distance
/// along the pass; and the noises the frames show, as weights.
pub(crate) struct Prepared {
    pub n: usize,
    pub b: Vec<Vector3<f64>>,
    pub diff: Vec<[Vector3<f64>; N_SENSORS]>,
    /// The sensors from their mean, the array centre, NED, m.
    pub offsets: Vec<[Vector3<f64>; N_SENSORS]>,
    pub x: Vec<Vector3<f64>>,
    pub s: Vec<f64>,
    /// The centre's rows' weights: along the field by its own noise (no
    /// attitude turns it), across by the INS's noise too.
    pub weight: Vec<Matrix3<f64>>,
    /// Each difference's noise per component (one rotation turns all
    /// sensors alike, and cancels).
    pub sigma_diff: [[f64; 3]; N_SENSORS],
}

impl Prepared {
    /// `frames` (time order) with every sensor finite; `None` under ten.
    pub fn new(frames: &[GeoFrame], offsets_m: &[Vector3<f64>; N_SENSORS]) -> Option<Self> {
        let frames: Vec<&GeoFrame> =
            frames.iter().filter(|f| f.b_ned_nt.iter().flatten().chain(&f.quaternion).all(|v| v.is_finite())).collect();
        let n = frames.len();
        if n < 10 {
            return None;
        }
        let main = |f: &GeoFrame| {
            let m = Vector3::from(f.main_field_ned_nt);
            if m.iter().all(|v| v.is_finite()) { m } else { Vector3::zeros() }
        };
        let sensors: Vec<[Vector3<f64>; N_SENSORS]> =
            frames.iter().map(|f| std::array::from_fn(|k| Vector3::from(f.b_ned_nt[k]))).collect();
        let centre: Vec<Vector3<f64>> =
            sensors.iter().map(|s| s.iter().sum::<Vector3<f64>>() / N_SENSORS as f64).collect();
        let b = frames.iter().zip(&centre).map(|(f, c)| c - main(f)).collect();
        let diff = sensors.iter().zip(&centre).map(|(s, c)| std::array::from_fn(|k| s[k] - c)).collect();
        let mean = offsets_m.iter().sum::<Vector3<f64>>() / N_SENSORS as f64;
        let offsets = frames
            .iter()
            .map(|f| {
                let r = crate::array_axes(f);
                std::array::from_fn(|k| r * (offsets_m[k] - mean))
            })
            .collect();
        let x: Vec<Vector3<f64>> = frames.iter().map(|f| Vector3::from(f.position_ned_m)).collect();
        let along = (x[n - 1] - x[0]).try_normalize(1e-9).unwrap_or_else(Vector3::x);
        let mid = x[n / 2];
        let s = x.iter().map(|p| (p - mid).dot(&along)).collect();
        let u: Vec<Vector3<f64>> = centre.iter().map(|c| c / c.norm()).collect();
        let sigma_along = noise_var(|j| centre[j].norm(), n).sqrt();
        // Across: two directions normal to the pass's mean field.
        let mean_u = u.iter().sum::<Vector3<f64>>().normalize();
        let e1 =
            mean_u.cross(&Vector3::x()).try_normalize(1e-6).unwrap_or_else(|| mean_u.cross(&Vector3::y()).normalize());
        let e2 = mean_u.cross(&e1);
        let sigma_across = ((noise_var(|j| centre[j].dot(&e1), n) + noise_var(|j| centre[j].dot(&e2), n)) / 2.0).sqrt();
        let diff_ref: &Vec<[Vector3<f64>; N_SENSORS]> = &diff;
        let sigma_diff = std::array::from_fn(|k| std::array::from_fn(|c| noise_var(|j| diff_ref[j][k][c], n).sqrt()));
        let weight = u
            .iter()
            .map(|u| {
                let uu = u * u.transpose();
                uu / sigma_along + (Matrix3::identity() - uu) / sigma_across.max(sigma_along)
            })
            .collect();
        Some(Self { n, b, diff, offsets, x, s, weight, sigma_diff })
    }

    /// Frame `j`'s weighted residual rows ([`ROWS`]) into `out`, for the
    /// predicted centre `bh` and differences `dh`.
    pub fn residual_rows(&self, j: usize, bh: &Vector3<f64>, dh: &[Vector3<f64>; N_SENSORS], out: &mut [f64]) {
        let rb = self.weight[j] * (self.b[j] - bh);
        for c in 0..3 {
            out[c] = rb[c];
            for k in 0..N_SENSORS {
                out[3 + 3 * k + c] = (self.diff[j][k][c] - dh[k][c]) / self.sigma_diff[k][c];
            }
        }
    }

    /// What a model of differences `predict(j)` explains of them, what it
    /// leaves and their noise, as sums of squares: eq. 24's misfit is
    /// `√((misfit − noise)/signal)`.
    pub fn misfit_parts(&self, predict: impl Fn(usize) -> [Vector3<f64>; N_SENSORS]) -> (f64, f64, f64) {
        let (mut signal, mut misfit, mut noise) = (0.0, 0.0, 0.0);
        for (j, measured) in self.diff.iter().enumerate() {
            let dh = predict(j);
            for k in 0..N_SENSORS {
                signal += dh[k].norm_squared();
                misfit += (measured[k] - dh[k]).norm_squared();
                noise += self.sigma_diff[k].iter().map(|s| s * s).sum::<f64>();
            }
        }
        (signal, misfit, noise)
    }
}

/// Eq. 24's misfit from [`Prepared::misfit_parts`].
pub(crate) fn misfit_rel((signal, misfit, noise): (f64, f64, f64)) -> f64 {
    ((misfit - noise).max(0.0) / signal.max(f64::MIN_POSITIVE)).sqrt()
}

/// The inflation of a fit's covariance (residuals of `rows` per frame):
/// residuals correlated from frame to frame (an AR(1) series of lag-one
/// correlation ρ) hold n(1 − ρ)/(1 + ρ) independent frames, so the σ grow
/// by that, and by the misfit beyond the noise (`χ²/dof` above 1).
pub(crate) fn inflation(r: &DVector<f64>, rows: usize, chi2_per_dof: f64) -> f64 {
    let cost = r.norm_squared();
    let lag: f64 = (0..r.len().saturating_sub(rows)).map(|k| r[k] * r[k + rows]).sum();
    let rho = (lag / cost.max(f64::MIN_POSITIVE)).clamp(0.0, 0.999);
    chi2_per_dof.max(1.0) * (1.0 + rho) / (1.0 - rho)
}

/// Fits the pass `frames` (time order; frames without all sensors are
/// left out), the array's sensors at `offsets_m` from its centre in its own
/// axes, from the first guess `source`, `moment`, background `b0`. `None`
/// when too few frames remain, or the fit is singular or does not converge.
pub fn fit(
    frames: &[GeoFrame],
    offsets_m: &[Vector3<f64>; N_SENSORS],
    source: Vector3<f64>,
    moment: Vector3<f64>,
    b0: Vector3<f64>,
) -> Option<DipoleFit> {
    let data = Prepared::new(frames, offsets_m)?;
    let Prepared { n, ref offsets, ref x, ref s, ref weight, ref sigma_diff, .. } = data;
    // Prediction of frame j: centre (3) and differences (3 per sensor).
    let predict = |p: &DVector<f64>, j: usize| -> (Vector3<f64>, [Vector3<f64>; N_SENSORS]) {
        let (xs, m) = (Vector3::new(p[0], p[1], p[2]), Vector3::new(p[3], p[4], p[5]));
        let at: [Vector3<f64>; N_SENSORS] = std::array::from_fn(|k| dipole::field_nt(&(x[j] + offsets[j][k] - xs), &m));
        let mean = at.iter().sum::<Vector3<f64>>() / N_SENSORS as f64;
        let bg = Vector3::new(p[6], p[7], p[8]) + Vector3::new(p[9], p[10], p[11]) * s[j];
        let g0 = gradient(p);
        (bg + mean, std::array::from_fn(|k| at[k] - mean + g0 * offsets[j][k]))
    };
    let residuals = |p: &DVector<f64>| -> DVector<f64> {
        let mut out = DVector::zeros(ROWS * n);
        for j in 0..n {
            let (bh, dh) = predict(p, j);
            data.residual_rows(j, &bh, &dh, &mut out.as_mut_slice()[ROWS * j..ROWS * (j + 1)]);
        }
        out
    };
    // ∂prediction/∂p, each frame's rows: source and moment through every
    // sensor's field, the background's own columns.
    let jacobian = |p: &DVector<f64>| -> DMatrix<f64> {
        let mut a = DMatrix::zeros(ROWS * n, UNKNOWNS);
        let (xs, m) = (Vector3::new(p[0], p[1], p[2]), Vector3::new(p[3], p[4], p[5]));
        for j in 0..n {
            let r: [Vector3<f64>; N_SENSORS] = std::array::from_fn(|k| x[j] + offsets[j][k] - xs);
            let d_xs: [Matrix3<f64>; N_SENSORS] = std::array::from_fn(|k| -dipole::jacobian_position(&r[k], &m));
            let d_m: [Matrix3<f64>; N_SENSORS] = std::array::from_fn(|k| dipole::jacobian_moment(&r[k]));
            let mean_xs = d_xs.iter().sum::<Matrix3<f64>>() / N_SENSORS as f64;
            let mean_m = d_m.iter().sum::<Matrix3<f64>>() / N_SENSORS as f64;
            let w = &weight[j];
            let (wx, wm) = (w * mean_xs, w * mean_m);
            for i in 0..3 {
                for c in 0..3 {
                    a[(ROWS * j + i, c)] = wx[(i, c)];
                    a[(ROWS * j + i, 3 + c)] = wm[(i, c)];
                    a[(ROWS * j + i, 6 + c)] = w[(i, c)];
                    a[(ROWS * j + i, 9 + c)] = w[(i, c)] * s[j];
                }
            }
            for k in 0..N_SENSORS {
                let (dx, dm) = (d_xs[k] - mean_xs, d_m[k] - mean_m);
                let o = offsets[j][k];
                // g0·o with g0 from its five components.
                let dg: [Vector3<f64>; 5] =
                    std::array::from_fn(|q| crate::tensor(&std::array::from_fn(|i| f64::from(i == q))) * o);
                for i in 0..3 {
                    let row = ROWS * j + 3 + 3 * k + i;
                    let scale = 1.0 / sigma_diff[k][i];
                    for c in 0..3 {
                        a[(row, c)] = dx[(i, c)] * scale;
                        a[(row, 3 + c)] = dm[(i, c)] * scale;
                    }
                    for (q, v) in dg.iter().enumerate() {
                        a[(row, 12 + q)] = v[i] * scale;
                    }
                }
            }
        }
        a
    };
    let mut p = DVector::zeros(UNKNOWNS);
    p.fixed_rows_mut::<3>(0).copy_from(&source);
    p.fixed_rows_mut::<3>(3).copy_from(&moment);
    p.fixed_rows_mut::<3>(6).copy_from(&b0);
    let mut r = residuals(&p);
    let mut cost = r.norm_squared();
    let mut lambda = 1e-3;
    let mut converged = false;
    for _ in 0..60 {
        let a = jacobian(&p);
        let normal = a.tr_mul(&a);
        let grad = a.tr_mul(&r);
        let mut damped = normal.clone();
        for i in 0..UNKNOWNS {
            damped[(i, i)] += lambda * normal[(i, i)].max(1e-12);
        }
        // r = data − prediction, a = ∂prediction/∂p: the step is (AᵀA)⁻¹Aᵀr.
        let step = damped.cholesky()?.solve(&grad);
        let trial = &p + &step;
        let r_trial = residuals(&trial);
        let c_trial = r_trial.norm_squared();
        if c_trial.is_finite() && c_trial <= cost {
            let small = step.fixed_rows::<3>(0).norm() < 1e-5;
            p = trial;
            r = r_trial;
            cost = c_trial;
            lambda = (lambda * 0.3).max(1e-9);
            if small {
                converged = true;
                break;
            }
        } else {
            lambda *= 10.0;
            if lambda > 1e8 {
                break;
            }
        }
    }
    if !converged {
        return None;
    }
    let a = jacobian(&p);
    let cov_all = a.tr_mul(&a).try_inverse()?;
    let dof = (ROWS * n - UNKNOWNS) as f64;
    let chi2_per_dof = cost / dof;
    let inflation = inflation(&r, ROWS, chi2_per_dof);
    Some(DipoleFit {
        source_ned_m: Vector3::new(p[0], p[1], p[2]),
        moment_ned_am2: Vector3::new(p[3], p[4], p[5]),
        cov: SMatrix::<f64, 6, 6>::from_fn(|i, j| cov_all[(i, j)] * inflation),
        misfit_rel: misfit_rel(data.misfit_parts(|j| predict(&p, j).1)),
        chi2_per_dof,
    })
}

/// The main field of the synthetic passes, NED, nT.
#[cfg(test)]
pub(crate) const MAIN_NT: Vector3<f64> = Vector3::new(17_000.0, 2_300.0, 48_000.0);

/// A synthetic pass for the fits' tests: the array flown along `track(t)`
/// (NED, m) at `heading` (rad), swaying 0.03 rad in roll and 0.02 in
/// pitch, 100 frames a second, over [`MAIN_NT`] plus `field`; every sensor
/// with `sigma_nt` of white noise, every vector turned by the INS's 0.8
/// mrad of attitude noise.
#[cfg(test)]
pub(crate) fn swaying_pass(
    frames: u64,
    track: impl Fn(f64) -> Vector3<f64>,
    heading: f64,
    sigma_nt: f64,
    offsets: &[Vector3<f64>; N_SENSORS],
    field: &dyn Fn(&Vector3<f64>) -> Vector3<f64>,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Vec<GeoFrame> {
    use magpipe_physics::rotation;
    use rand_distr::{Distribution, Normal};
    let noise = Normal::new(0.0, 1.0).expect("a unit normal");
    (0..frames)
        .map(|i| {
            let t = i as f64 * 0.01;
            let x = track(t);
            let r = rotation::from_heading_pitch_roll(heading, 0.02 * (1.1 * t).cos(), 0.03 * (1.6 * t).sin());
            let turn = rotation::exact(&Vector3::from_fn(|_, _| 8e-4 * noise.sample(rng)));
            let q = nalgebra::UnitQuaternion::from_rotation_matrix(&r);
            GeoFrame {
                seq: i,
                t_s: t,
                position_ned_m: x.into(),
                quaternion: [q.w, q.i, q.j, q.k],
                b_ned_nt: std::array::from_fn(|k| {
                    let at = x + r * offsets[k];
                    let n = Vector3::from_fn(|_, _| sigma_nt * noise.sample(rng));
                    (turn * (MAIN_NT + field(&at)) + n).into()
                }),
                ..GeoFrame::default()
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// A swaying pass over a dipole, each of four sensors 0.25 m from the
    /// centre with 1 nT of noise, the INS's attitude noise in the vectors.
    #[test]
    fn a_noisy_pass_gives_the_dipole_back_within_its_sigma() {
        let (m, source) = (Vector3::new(2.0, 1.0, 4.0), Vector3::new(0.5, 0.8, 2.5));
        let offsets = [[0.25, 0.0, 0.0], [0.0, 0.25, 0.0], [-0.25, 0.0, 0.0], [0.0, -0.25, 0.0]].map(Vector3::from);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (mut worst, mut chi2) = (0.0f64, Vec::new());
        for trial in 0..8 {
            let track = |t: f64| Vector3::new(-8.0 + 2.0 * t, 0.3 * (0.5 * t).sin(), 0.0);
            let field = |at: &Vector3<f64>| dipole::field_nt(&(at - source), &m);
            let frames = swaying_pass(800, track, 0.1, 1.0, &offsets, &field, &mut rng);
            let guess = source + Vector3::new(0.3, -0.2, -0.5) * (1.0 + trial as f64 / 8.0);
            let f = fit(&frames, &offsets, guess, m * 0.7, MAIN_NT).unwrap();
            let e = f.source_ned_m - source;
            let sd = f.cov.diagonal().map(f64::sqrt);
            worst = (0..3).map(|i| (e[i] / sd[i]).abs()).fold(worst, f64::max);
            assert!(e.norm() < 0.025, "{e}");
            eprintln!("error {:.3} m, misfit {:.3}", e.norm(), f.misfit_rel);
            assert!(f.misfit_rel < 0.12, "{}", f.misfit_rel);
            chi2.push(f.chi2_per_dof);
        }
        eprintln!("largest |error|/σ {worst:.2}, χ²/dof {chi2:.3?}");
        // Measured: errors 5–19 mm, the largest of 24 1.7 σ, χ²/dof
        // 0.98–1.04: the σ are what the errors are, neither larger nor smaller.
        assert!((0.8..3.0).contains(&worst), "largest |error|/σ {worst}");
        assert!(chi2.iter().all(|c| (0.95..1.06).contains(c)), "{chi2:?}");
    }
}
