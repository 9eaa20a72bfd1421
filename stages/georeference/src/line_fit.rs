//! A line source fitted to what the sensors measured (docs/method.md §9
//! eq. 27): the passes over one pipe or cable, each frame's centre field
//! and each sensor's difference from it predicted by an infinite straight
//! line — a current (eq. 25) and a moment per length across it (eq. 26) —
//! seen at the sensors' own positions, over each pass's own background
//! (constant field, trend along the pass, constant gradient, as the dipole
//! fit's), weighted by the noise the frames show.
//!
//! The line is a point, an azimuth and a dip: one pass fixes the point
//! across the line, its depth and its azimuth (the array sees the field
//! not change along the line); passes along it fix its dip. The strengths
//! enter linearly; the geometry by Levenberg–Marquardt from a first guess.

use magpipe_physics::line_source::{Segment, line_current_field_nt, magnetised_line_field_nt};
use magpipe_schemas::{GeoFrame, N_SENSORS};
use nalgebra::{DMatrix, DVector, Matrix3, SMatrix, Vector3};

use crate::dipole_fit::{Prepared, ROWS, inflation, misfit_rel};

/// The unknowns the line has: across, down (m), azimuth, dip (rad),
/// current (A), moment per length across and normal to it (A·m).
pub const GLOBALS: usize = 7;
/// A pass's background: field (3), its trend along the pass (3),
/// gradient (5: `nn, ne, nd, ee, ed`).
const LOCAL: usize = 11;

/// Which strengths the line carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LineModel {
    /// A current only: a cable, a pipe's cathodic protection (field ∝ 1/ρ).
    Current,
    /// A moment per length only: a steel pipe without current (∝ 1/ρ²).
    Magnetised,
    Both,
}

impl LineModel {
    fn free(self) -> [bool; 3] {
        match self {
            LineModel::Current => [true, false, false],
            LineModel::Magnetised => [false, true, true],
            LineModel::Both => [true, true, true],
        }
    }
}

/// A straight line: a point of it (NED, m), its azimuth from north towards
/// east and its dip below the horizontal, rad; infinite, or ending where
/// `ends` says, m along it from the point (a segment that meets another at
/// a bend ends there: beyond, its field is the other's).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineGeometry {
    pub point_ned_m: Vector3<f64>,
    pub azimuth_rad: f64,
    pub dip_rad: f64,
    pub ends: Option<[f64; 2]>,
}

impl LineGeometry {
    pub fn direction(&self) -> Vector3<f64> {
        let (a, d) = (self.azimuth_rad, self.dip_rad);
        Vector3::new(d.cos() * a.cos(), d.cos() * a.sin(), d.sin())
    }

    /// Horizontal, to the right of the direction.
    pub fn across(&self) -> Vector3<f64> {
        Vector3::new(-self.azimuth_rad.sin(), self.azimuth_rad.cos(), 0.0)
    }

    /// Normal to the direction and `across`: down for a level line.
    pub fn normal(&self) -> Vector3<f64> {
        self.direction().cross(&self.across())
    }

    /// The fields at `x` of a unit current, a unit moment per length
    /// across and a unit one normal to the line (eqs. 25–26).
    fn unit_fields(&self, x: &Vector3<f64>) -> [Vector3<f64>; 3] {
        let (p, u) = (self.point_ned_m, self.direction());
        if let Some([ta, tb]) = self.ends {
            let piece = |current_a: f64, moment_am: Vector3<f64>| {
                Segment { a: p + u * ta, b: p + u * tb, current_a, moment_am }.field_nt(x)
            };
            return [piece(1.0, Vector3::zeros()), piece(0.0, self.across()), piece(0.0, self.normal())];
        }
        [
            line_current_field_nt(x, &p, &u, 1.0),
            magnetised_line_field_nt(x, &p, &u, &self.across()),
            magnetised_line_field_nt(x, &p, &u, &self.normal()),
        ]
    }

    /// The field at `x` of the line carrying `s`.
    pub fn field_nt(&self, x: &Vector3<f64>, s: &Strengths) -> Vector3<f64> {
        let f = self.unit_fields(x);
        f[0] * s.current_a + f[1] * s.moment_across_am + f[2] * s.moment_normal_am
    }

    /// The same line pointing the other way, its azimuth in [0°, 180°), and
    /// the strengths that keep its field.
    pub fn canonical(&self, s: &Strengths) -> (LineGeometry, Strengths) {
        let a = self.azimuth_rad.rem_euclid(2.0 * std::f64::consts::PI);
        if a < std::f64::consts::PI {
            return (LineGeometry { azimuth_rad: a, ..*self }, *s);
        }
        // û and `across` turn over; `normal` = û × across stays.
        let flipped = LineGeometry {
            azimuth_rad: a - std::f64::consts::PI,
            dip_rad: -self.dip_rad,
            ends: self.ends.map(|[a, b]| [-b, -a]),
            ..*self
        };
        (flipped, Strengths { current_a: -s.current_a, moment_across_am: -s.moment_across_am, ..*s })
    }
}

/// A line's strengths: current along its direction (A), moment per length
/// across it and normal to it (A·m²/m = A·m).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Strengths {
    pub current_a: f64,
    pub moment_across_am: f64,
    pub moment_normal_am: f64,
}

/// The fit's result.
#[derive(Debug, Clone, PartialEq)]
pub struct LineFit {
    /// Its point is the first guess's, moved across and down onto the line.
    pub geometry: LineGeometry,
    pub strengths: Strengths,
    pub model: LineModel,
    /// Of the [`GLOBALS`] (across and down at the point, azimuth, dip,
    /// current, moments), inflated as the dipole fit's; zero where an
    /// unknown was held.
    pub cov: SMatrix<f64, GLOBALS, GLOBALS>,
    pub chi2_per_dof: f64,
    /// What the line leaves of the sensors' differences beyond their noise,
    /// over what it explains (eq. 24's measure).
    pub misfit_rel: f64,
}

impl LineFit {
    pub fn sigma(&self, i: usize) -> f64 {
        self.cov[(i, i)].max(0.0).sqrt()
    }

    /// The moment per length across the line, its size, A·m.
    pub fn moment_am(&self) -> f64 {
        self.strengths.moment_across_am.hypot(self.strengths.moment_normal_am)
    }
}

/// Below this many σ a strength is not in the data and its model is
/// dropped (the line is then the other model, refitted).
pub const SIGNIFICANT_SIGMA: f64 = 5.0;

/// The passes `passes` (each one time-ordered run of frames) fitted with
/// the line `guess`, its model chosen by fit: both strengths first, then a
/// strength the data do not hold above [`SIGNIFICANT_SIGMA`] dropped and
/// the other model refitted. The dip is held at the guess's unless
/// `free_dip`. `None` when the passes have too few frames, or no fit
/// converges.
pub fn fit_line(
    passes: &[&[GeoFrame]],
    offsets_m: &[Vector3<f64>; N_SENSORS],
    guess: &LineGeometry,
    free_dip: bool,
) -> Option<LineFit> {
    let data: Vec<Prepared> = passes.iter().filter_map(|p| Prepared::new(p, offsets_m)).collect();
    if data.is_empty() {
        return None;
    }
    let both = fit(&data, guess, LineModel::Both, free_dip)?;
    let t_current = both.strengths.current_a.abs() / both.sigma(4);
    let m = nalgebra::Vector2::new(both.strengths.moment_across_am, both.strengths.moment_normal_am);
    let c = both.cov.fixed_view::<2, 2>(5, 5).into_owned();
    let t_moment = c.try_inverse().map_or(0.0, |ci| (m.transpose() * ci * m)[(0, 0)].max(0.0).sqrt());
    let refit = |model| fit(&data, &both.geometry, model, free_dip);
    match (t_current >= SIGNIFICANT_SIGMA, t_moment >= SIGNIFICANT_SIGMA) {
        (true, true) => Some(both),
        (true, false) => refit(LineModel::Current),
        (false, true) => refit(LineModel::Magnetised),
        (false, false) => {
            let (a, b) = (refit(LineModel::Current), refit(LineModel::Magnetised));
            match (a, b) {
                (Some(a), Some(b)) => Some(if a.chi2_per_dof <= b.chi2_per_dof { a } else { b }),
                (a, b) => a.or(b),
            }
        }
    }
}

/// Frame `j` of `d` as weighted rows: the centre `centre` plus the mean of
/// `at` (the sensors' fields), the differences `at_k − mean + g·o_k`.
fn rows(
    d: &Prepared,
    j: usize,
    centre: &Vector3<f64>,
    at: &[Vector3<f64>; N_SENSORS],
    g: &Matrix3<f64>,
) -> [f64; ROWS] {
    let mean = at.iter().sum::<Vector3<f64>>() / N_SENSORS as f64;
    let wc = d.weight[j] * (centre + mean);
    let mut out = [0.0; ROWS];
    for c in 0..3 {
        out[c] = wc[c];
        for k in 0..N_SENSORS {
            out[3 + 3 * k + c] = (at[k][c] - mean[c] + (g * d.offsets[j][k])[c]) / d.sigma_diff[k][c];
        }
    }
    out
}

/// One model, from `guess` (strengths solved first with the geometry held,
/// then everything free by Levenberg–Marquardt).
fn fit(data: &[Prepared], guess: &LineGeometry, model: LineModel, free_dip: bool) -> Option<LineFit> {
    let strengths = model.free();
    let geometry_free = [true, true, true, free_dip];
    let mut p = DVector::zeros(GLOBALS + LOCAL * data.len());
    let held: [bool; GLOBALS] = std::array::from_fn(|i| if i < 4 { false } else { strengths[i - 4] });
    let step = solve(data, guess, &p, &held, 0.0)?;
    p += step.0;
    let free: [bool; GLOBALS] = std::array::from_fn(|i| if i < 4 { geometry_free[i] } else { strengths[i - 4] });
    let mut cost = cost_of(data, guess, &p);
    let mut lambda = 1e-3;
    let mut converged = false;
    for _ in 0..80 {
        let Some((step, _)) = solve(data, guess, &p, &free, lambda) else { break };
        let trial = &p + &step;
        let c_trial = cost_of(data, guess, &trial);
        if c_trial.is_finite() && c_trial <= cost {
            let small = step[0].abs().max(step[1].abs()) < 1e-6 && step[2].abs().max(step[3].abs()) < 1e-7;
            p = trial;
            cost = c_trial;
            lambda = (lambda * 0.3).max(1e-9);
            if small {
                converged = true;
                break;
            }
        } else {
            lambda *= 10.0;
            if lambda > 1e8 {
                // No step lowers the cost: at its minimum to rounding.
                converged = step.iter().all(|v| v.is_finite());
                break;
            }
        }
    }
    if !converged {
        return None;
    }
    let (_, normal) = solve(data, guess, &p, &free, 0.0)?;
    let cov_all = normal.try_inverse()?;
    let frames: usize = data.iter().map(|d| d.n).sum();
    let unknowns = free.iter().filter(|f| **f).count() + LOCAL * data.len();
    let chi2_per_dof = cost / (ROWS * frames).saturating_sub(unknowns).max(1) as f64;
    let residuals = residual_vector(data, guess, &p);
    let inflation = inflation(&residuals, ROWS, chi2_per_dof);
    let index = columns(&free);
    let cov = SMatrix::<f64, GLOBALS, GLOBALS>::from_fn(|i, j| match (index[i], index[j]) {
        (Some(a), Some(b)) => cov_all[(a, b)] * inflation,
        _ => 0.0,
    });
    let geometry = geometry_of(guess, &p);
    let s = Strengths { current_a: p[4], moment_across_am: p[5], moment_normal_am: p[6] };
    let (mut signal, mut misfit, mut noise) = (0.0, 0.0, 0.0);
    for (i, d) in data.iter().enumerate() {
        let parts = d.misfit_parts(|j| {
            let at: [Vector3<f64>; N_SENSORS] =
                std::array::from_fn(|k| geometry.field_nt(&(d.x[j] + d.offsets[j][k]), &s));
            let mean = at.iter().sum::<Vector3<f64>>() / N_SENSORS as f64;
            let g = background_gradient(&p, i);
            std::array::from_fn(|k| at[k] - mean + g * d.offsets[j][k])
        });
        signal += parts.0;
        misfit += parts.1;
        noise += parts.2;
    }
    Some(LineFit { geometry, strengths: s, model, cov, chi2_per_dof, misfit_rel: misfit_rel((signal, misfit, noise)) })
}

/// The line of the parameters `p`: the guess moved across and down, turned
/// and tilted.
fn geometry_of(guess: &LineGeometry, p: &DVector<f64>) -> LineGeometry {
    LineGeometry {
        point_ned_m: guess.point_ned_m + guess.across() * p[0] + Vector3::z() * p[1],
        azimuth_rad: guess.azimuth_rad + p[2],
        dip_rad: guess.dip_rad + p[3],
        ends: guess.ends,
    }
}

fn background_gradient(p: &DVector<f64>, pass: usize) -> Matrix3<f64> {
    let o = GLOBALS + LOCAL * pass + 6;
    crate::tensor(&[p[o], p[o + 1], p[o + 2], p[o + 3], p[o + 4]])
}

/// The column of each global unknown among the free ones.
fn columns(free: &[bool; GLOBALS]) -> [Option<usize>; GLOBALS] {
    let mut next = 0;
    std::array::from_fn(|i| {
        free[i].then(|| {
            next += 1;
            next - 1
        })
    })
}

/// Frame `j` of pass `i`: its predicted rows at `p`, and the sensors' unit
/// fields of the line there.
fn predicted(d: &Prepared, i: usize, j: usize, line: &LineGeometry, p: &DVector<f64>) -> [f64; ROWS] {
    let s = Strengths { current_a: p[4], moment_across_am: p[5], moment_normal_am: p[6] };
    let at: [Vector3<f64>; N_SENSORS] = std::array::from_fn(|k| line.field_nt(&(d.x[j] + d.offsets[j][k]), &s));
    let o = GLOBALS + LOCAL * i;
    let centre = Vector3::new(p[o], p[o + 1], p[o + 2]) + Vector3::new(p[o + 3], p[o + 4], p[o + 5]) * d.s[j];
    rows(d, j, &centre, &at, &background_gradient(p, i))
}

fn measured(d: &Prepared, j: usize) -> [f64; ROWS] {
    let mut out = [0.0; ROWS];
    d.residual_rows(j, &Vector3::zeros(), &[Vector3::zeros(); N_SENSORS], &mut out);
    out
}

fn residual_vector(data: &[Prepared], guess: &LineGeometry, p: &DVector<f64>) -> DVector<f64> {
    let line = geometry_of(guess, p);
    let frames: usize = data.iter().map(|d| d.n).sum();
    let mut r = DVector::zeros(ROWS * frames);
    let mut row = 0;
    for (i, d) in data.iter().enumerate() {
        for j in 0..d.n {
            let (y, yh) = (measured(d, j), predicted(d, i, j, &line, p));
            for q in 0..ROWS {
                r[row + q] = y[q] - yh[q];
            }
            row += ROWS;
        }
    }
    r
}

fn cost_of(data: &[Prepared], guess: &LineGeometry, p: &DVector<f64>) -> f64 {
    residual_vector(data, guess, p).norm_squared()
}

/// The damped Gauss–Newton step at `p` over the `free` global unknowns and
/// every pass's background, and the undamped normal matrix.
fn solve(
    data: &[Prepared],
    guess: &LineGeometry,
    p: &DVector<f64>,
    free: &[bool; GLOBALS],
    lambda: f64,
) -> Option<(DVector<f64>, DMatrix<f64>)> {
    let index = columns(free);
    let globals = free.iter().filter(|f| **f).count();
    let size = globals + LOCAL * data.len();
    let mut normal = DMatrix::<f64>::zeros(size, size);
    let mut rhs = DVector::<f64>::zeros(size);
    let line = geometry_of(guess, p);
    let steps = [1e-4, 1e-4, 1e-5, 1e-5];
    let shifted: Vec<[LineGeometry; 2]> = (0..4)
        .map(|g| {
            [-1.0, 1.0].map(|sign| {
                let mut q = p.clone();
                q[g] += sign * steps[g];
                geometry_of(guess, &q)
            })
        })
        .collect();
    let s = Strengths { current_a: p[4], moment_across_am: p[5], moment_normal_am: p[6] };
    let zero = Matrix3::zeros();
    let mut jac = vec![[0.0; ROWS]; globals + LOCAL];
    let mut cols = vec![0usize; globals + LOCAL];
    for (i, d) in data.iter().enumerate() {
        for (q, c) in cols.iter_mut().enumerate().skip(globals) {
            *c = globals + LOCAL * i + (q - globals);
        }
        for j in 0..d.n {
            let y = measured(d, j);
            let yh = predicted(d, i, j, &line, p);
            let x: [Vector3<f64>; N_SENSORS] = std::array::from_fn(|k| d.x[j] + d.offsets[j][k]);
            let units: [[Vector3<f64>; 3]; N_SENSORS] = std::array::from_fn(|k| line.unit_fields(&x[k]));
            for g in 0..GLOBALS {
                let Some(col) = index[g] else { continue };
                cols[col] = col;
                let at: [Vector3<f64>; N_SENSORS] = if g < 4 {
                    let [lo, hi] = &shifted[g];
                    std::array::from_fn(|k| (hi.field_nt(&x[k], &s) - lo.field_nt(&x[k], &s)) / (2.0 * steps[g]))
                } else {
                    std::array::from_fn(|k| units[k][g - 4])
                };
                jac[col] = rows(d, j, &Vector3::zeros(), &at, &zero);
            }
            let none = [Vector3::zeros(); N_SENSORS];
            for c in 0..3 {
                let e = Vector3::ith(c, 1.0);
                jac[globals + c] = rows(d, j, &e, &none, &zero);
                jac[globals + 3 + c] = rows(d, j, &(e * d.s[j]), &none, &zero);
            }
            for q in 0..5 {
                let g = crate::tensor(&std::array::from_fn(|i| f64::from(i == q)));
                jac[globals + 6 + q] = rows(d, j, &Vector3::zeros(), &none, &g);
            }
            for a in 0..jac.len() {
                let ra: f64 = (0..ROWS).map(|q| jac[a][q] * (y[q] - yh[q])).sum();
                rhs[cols[a]] += ra;
                for b in a..jac.len() {
                    let v: f64 = (0..ROWS).map(|q| jac[a][q] * jac[b][q]).sum();
                    normal[(cols[a], cols[b])] += v;
                    if a != b {
                        normal[(cols[b], cols[a])] += v;
                    }
                }
            }
        }
    }
    let mut damped = normal.clone();
    for i in 0..size {
        damped[(i, i)] += lambda * normal[(i, i)].max(1e-12);
    }
    let step_free = damped.cholesky()?.solve(&rhs);
    let mut step = DVector::zeros(p.len());
    for g in 0..GLOBALS {
        if let Some(c) = index[g] {
            step[g] = step_free[c];
        }
    }
    for q in 0..LOCAL * data.len() {
        step[GLOBALS + q] = step_free[globals + q];
    }
    Some((step, normal))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    const CROSS_M: [[f64; 3]; 4] = [[0.25, 0.0, 0.0], [0.0, 0.25, 0.0], [-0.25, 0.0, 0.0], [0.0, -0.25, 0.0]];

    /// Passes north at 2 m/s, 1.5 m up, 2 m apart, across a line; 0.3 nT of
    /// noise per sensor, the sway and INS noise of the twin's survey.
    fn passes(line: &LineGeometry, s: &Strengths, n_passes: usize, seed: u64) -> Vec<Vec<GeoFrame>> {
        passes_over(line, n_passes, seed, &|x| line.field_nt(x, s))
    }

    fn passes_over(
        line: &LineGeometry,
        n_passes: usize,
        seed: u64,
        field: &dyn Fn(&Vector3<f64>) -> Vector3<f64>,
    ) -> Vec<Vec<GeoFrame>> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let offsets = CROSS_M.map(Vector3::from);
        (0..n_passes)
            .map(|p| {
                let east = -4.0 + 2.0 * p as f64;
                // Where this pass crosses the line.
                let u = line.direction();
                let north = line.point_ned_m.x + (east - line.point_ned_m.y) * u.x / u.y;
                let track = |t: f64| Vector3::new(north - 6.0 + 2.0 * t, east, -1.5);
                crate::dipole_fit::swaying_pass(600, track, 0.0, 0.3, &offsets, field, &mut rng)
            })
            .collect()
    }

    #[test]
    fn a_leg_that_ends_at_a_bend_is_fitted_as_ending_there() {
        // 0.5 A from the west at 80° to a bend at the origin: passes 2–8 m
        // west of the bend see the leg end there (the other leg's field,
        // known, left out of the data as the stage takes it out).
        let leg = Vector3::new(80f64.to_radians().cos(), 80f64.to_radians().sin(), 0.0);
        let bend = Vector3::new(0.0, 0.0, 1.0);
        let first = Segment { a: bend - leg * 500.0, b: bend, current_a: 0.5, moment_am: Vector3::zeros() };
        let truth = LineGeometry {
            point_ned_m: bend - leg * 5.0,
            azimuth_rad: 80f64.to_radians(),
            dip_rad: 0.0,
            ends: Some([-495.0, 5.0]),
        };
        let frames: Vec<Vec<GeoFrame>> = passes_over(&truth, 4, 7, &|x| first.field_nt(x))
            .into_iter()
            .map(|p| p.into_iter().filter(|f| f.position_ned_m[1] < -1.0).collect())
            .collect();
        let refs: Vec<&[GeoFrame]> = frames.iter().map(|p| p.as_slice()).collect();
        let guess = LineGeometry {
            point_ned_m: truth.point_ned_m + Vector3::new(0.2, 0.0, 0.3),
            azimuth_rad: 82f64.to_radians(),
            ..truth
        };
        let f = fit_line(&refs, &CROSS_M.map(Vector3::from), &guess, true).expect("converges");
        let d = f.geometry.point_ned_m - truth.point_ned_m;
        // Measured: 1 mm across, 1 mm in depth, 0.1 % in current.
        assert!(d.dot(&truth.across()).abs() < 0.005 && d.z.abs() < 0.005, "{d}");
        assert!((f.strengths.current_a - 0.5).abs() < 0.005, "{:?}", f.strengths);
        assert_eq!(f.model, LineModel::Current);
    }

    #[test]
    fn a_current_and_a_magnetised_pipe_are_told_apart_and_located_within_their_sigma() {
        let line = LineGeometry {
            point_ned_m: Vector3::new(0.0, 0.0, 1.0),
            azimuth_rad: 100f64.to_radians(),
            dip_rad: 0.0,
            ends: None,
        };
        let cases = [
            (LineModel::Current, Strengths { current_a: 0.5, ..Default::default() }),
            (LineModel::Magnetised, Strengths { current_a: 0.0, moment_across_am: 0.6, moment_normal_am: -0.9 }),
        ];
        let offsets = CROSS_M.map(Vector3::from);
        let mut worst = 0.0f64;
        for (want, s) in cases {
            for seed in 0..3 {
                let frames = passes(&line, &s, 3, seed);
                let refs: Vec<&[GeoFrame]> = frames.iter().map(|p| p.as_slice()).collect();
                let guess = LineGeometry {
                    point_ned_m: Vector3::new(0.3, 0.0, 1.6),
                    azimuth_rad: 92f64.to_radians(),
                    dip_rad: 0.0,
                    ends: None,
                };
                let f = fit_line(&refs, &offsets, &guess, true).expect("converges");
                let (g, got) = f.geometry.canonical(&f.strengths);
                let (t, truth) = line.canonical(&s);
                assert_eq!(f.model, want, "seed {seed}: {f:?}");
                // Across and down at the fit's point.
                let d = g.point_ned_m - t.point_ned_m;
                let across = d.dot(&t.across());
                let down = (d - t.direction() * d.dot(&t.direction())).z;
                let errors = [
                    across / f.sigma(0),
                    down / f.sigma(1),
                    (g.azimuth_rad - t.azimuth_rad) / f.sigma(2),
                    if want == LineModel::Current {
                        (got.current_a - truth.current_a) / f.sigma(4)
                    } else {
                        (got.moment_normal_am - truth.moment_normal_am) / f.sigma(6)
                    },
                ];
                eprintln!(
                    "{want:?} seed {seed}: across {across:+.4} m, down {down:+.4} m (σ {:.4}, {:.4}), azimuth {:+.3}° (σ {:.3}°), I {:.4} A, λ ({:.4}, {:.4}) A·m, χ²/dof {:.3}, errors/σ {errors:.2?}",
                    f.sigma(0),
                    f.sigma(1),
                    (g.azimuth_rad - t.azimuth_rad).to_degrees(),
                    f.sigma(2).to_degrees(),
                    got.current_a,
                    got.moment_across_am,
                    got.moment_normal_am,
                    f.chi2_per_dof
                );
                assert!(across.abs() < 0.02 && down.abs() < 0.02, "{across} {down}");
                assert!((g.azimuth_rad - t.azimuth_rad).abs() < 0.5f64.to_radians());
                worst = errors.iter().fold(worst, |w, e| w.max(e.abs()));
                assert!((0.95..1.08).contains(&f.chi2_per_dof), "{}", f.chi2_per_dof);
            }
        }
        // 24 errors of honest σ: the largest between 1 and 3.5 σ.
        assert!((0.8..3.5).contains(&worst), "largest |error|/σ {worst}");
    }
}
