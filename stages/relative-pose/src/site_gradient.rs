//! The lab's gradient, measured in the pre-calibration sweep and taken out
//! of the calibration (docs/method.md §6, "Site gradient", eqs. 17b–17c).
//!
//! In a lab whose field is not uniform, the sweep's reference (the scalar
//! sensor, elsewhere) and its vector matching both take part of the
//! gradient into the calibration. Per window of still attitude the array's
//! mean vectors, through the calibration under test, differ from the base
//! sensor's by
//!
//! ```text
//! D_kw = R_wᵀ G R_w Δp_k + d_k + E_k b_w
//! ```
//!
//! with `G` the lab's gradient (symmetric, traceless, constant) in a lab
//! frame whose `z` is the field's direction, `R_w` the window's attitude in
//! it — `R_w b̂_w = ẑ` fixes two of its angles, the third, `φ_w` about the
//! field, is fitted —, `Δp_k` the sensor's nominal offset from the base,
//! and `d_k`, `E_k` the calibration's errors relative to the base: an
//! offset and a reading matrix (rotation, scales, cross-terms). A real
//! gradient turns with the array; an error stays in the array's axes, so a
//! sweep that tilts the array tells them apart, including what no single
//! attitude can: offsets along the baselines (which look like the gradient
//! along the field) and the rotations that mimic a symmetric tensor.
//! One window's `φ` is the frame's free angle, held at 0.
//!
//! [`correct`] then moves each sensor's pre-calibration reference from the
//! scalar sensor to the sensor (eq. 17c) and takes the gradient's part of
//! every window out of the sweep's rotation fit.

use magpipe_physics::least_squares::{self, Options, ParamSpec};
use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_physics::tensor_invariants::tensor;
use magpipe_precal::moments::{Matrix9, ShiftedWindow, Vector9, reference_shift};
use magpipe_schemas::frame::{N_SENSORS, Phase, SensorFrame};
use nalgebra::{DVector, Matrix3, Rotation3, Vector3};

use crate::sweep::SweepAccumulator;

/// A window closes when the base sensor's field direction has turned this
/// far from its first frame (the attitude is no longer still).
const WINDOW_TURN_RAD: f64 = 0.5 * std::f64::consts::PI / 180.0;
/// Frames of a window at most (a long dwell is split; each part still
/// counts).
const WINDOW_MAX_FRAMES: usize = 2000;
/// Fewer frames than this make no window (a slew between dwells).
const WINDOW_MIN_FRAMES: usize = 50;
/// A sample further than this many robust σ from its window's median is a
/// spike and left out of the window's mean.
const SPIKE_SIGMA: f64 = 5.0;

/// The mean vectors of one still attitude.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    /// Mean of each sensor's vector, nT, in the frame the caller chose
    /// (pre-calibrated axes, or the platform's through the poses).
    pub mean_nt: [Vector3<f64>; N_SENSORS],
    /// Standard error of each mean, nT (per component, from the window's
    /// own spread).
    pub sigma_nt: [f64; N_SENSORS],
    pub frames: usize,
}

/// Cuts the sweep into windows of still attitude, frame by frame.
#[derive(Debug, Clone)]
pub struct SweepWindows {
    base: usize,
    open: Vec<[Vector3<f64>; N_SENSORS]>,
    /// Frames whose direction left the window's: a new attitude when the
    /// next ones agree, a spike (kept, the mean's gate drops it) when not.
    pending: Vec<[Vector3<f64>; N_SENSORS]>,
    windows: Vec<Window>,
}

/// Frames in a row that must leave the window's direction to end it.
const TURN_FRAMES: usize = 3;

impl SweepWindows {
    pub fn new(base: usize) -> Self {
        Self { base, open: Vec::new(), pending: Vec::new(), windows: Vec::new() }
    }

    /// Takes a frame: sweep frames with every sensor usable count; a frame
    /// of another phase ends the window.
    pub fn push<F: SensorFrame>(&mut self, f: &F) {
        if f.phase() != Some(Phase::Precal) {
            self.close();
        } else if (0..N_SENSORS).all(|k| f.sensor_ok(k)) {
            self.push_vectors(std::array::from_fn(|k| f.vector_nt(k)));
        }
    }

    /// Takes one usable sweep frame's vectors (a frame with a non-finite
    /// component is skipped).
    pub fn push_vectors(&mut self, vectors_nt: [[f64; 3]; N_SENSORS]) {
        if !vectors_nt.iter().flatten().all(|c| c.is_finite()) {
            return;
        }
        let v: [Vector3<f64>; N_SENSORS] = vectors_nt.map(Vector3::from);
        let turned = self.open.first().is_some_and(|first| first[self.base].angle(&v[self.base]) > WINDOW_TURN_RAD);
        if !turned {
            self.open.append(&mut self.pending);
            self.open.push(v);
            if self.open.len() >= WINDOW_MAX_FRAMES {
                self.close();
            }
            return;
        }
        self.pending.push(v);
        if self.pending.len() >= TURN_FRAMES {
            let next = std::mem::take(&mut self.pending);
            self.close_open();
            self.open = next;
        }
    }

    /// Maps every mean and every held frame, sensor by sensor (an affine
    /// change of axes: the means stay means).
    pub fn map_means(&mut self, f: impl Fn(usize, Vector3<f64>) -> Vector3<f64>) {
        for w in &mut self.windows {
            for (k, m) in w.mean_nt.iter_mut().enumerate() {
                *m = f(k, *m);
            }
        }
        for v in self.open.iter_mut().chain(self.pending.iter_mut()) {
            for (k, m) in v.iter_mut().enumerate() {
                *m = f(k, *m);
            }
        }
    }

    /// The windows so far, the open one closed.
    pub fn finish(mut self) -> Vec<Window> {
        self.close();
        self.windows
    }

    fn close(&mut self) {
        self.open.append(&mut self.pending);
        self.close_open();
    }

    fn close_open(&mut self) {
        let frames = std::mem::take(&mut self.open);
        if frames.len() < WINDOW_MIN_FRAMES {
            return;
        }
        let mut mean_nt = [Vector3::zeros(); N_SENSORS];
        let mut sigma_nt = [0.0; N_SENSORS];
        let mut used = usize::MAX;
        for k in 0..N_SENSORS {
            let mut var = 0.0;
            for a in 0..3 {
                let mut x: Vec<f64> = frames.iter().map(|f| f[k][a]).collect();
                let (median, robust) = median_and_sigma(&mut x);
                // Half the plain σ as a floor: a quantised sensor that hardly
                // moves has a MAD of 0, and no sample of it is a spike.
                let plain = (x.iter().map(|v| (v - median).powi(2)).sum::<f64>() / x.len() as f64).sqrt();
                let limit = SPIKE_SIGMA * robust.max(plain / 2.0);
                let kept: Vec<f64> = x.into_iter().filter(|v| (v - median).abs() <= limit).collect();
                let n = kept.len() as f64;
                let m = kept.iter().sum::<f64>() / n;
                mean_nt[k][a] = m;
                var += kept.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0) / n;
                used = used.min(kept.len());
            }
            sigma_nt[k] = (var / 3.0).sqrt();
        }
        self.windows.push(Window { mean_nt, sigma_nt, frames: used });
    }
}

/// Median and robust σ (1.4826 × the median absolute deviation); sorts `x`.
fn median_and_sigma(x: &mut [f64]) -> (f64, f64) {
    let median_of = |v: &mut [f64]| {
        v.sort_by(f64::total_cmp);
        let n = v.len();
        if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
    };
    let median = median_of(x);
    let mut dev: Vec<f64> = x.iter().map(|v| (v - median).abs()).collect();
    (median, 1.4826 * median_of(&mut dev))
}

/// What the sweep says of the lab's gradient and of the calibration's
/// relative errors (eq. 17b).
#[derive(Debug, Clone, PartialEq)]
pub struct SiteGradient {
    /// `G` in the field-aligned lab frame (`z` along the field; `x` set by
    /// one window's attitude), nT/m.
    pub gradient_nt_per_m: Matrix3<f64>,
    /// `b̂ᵀ G b̂`: how fast the magnitude changes along the field, nT/m, and its σ.
    pub along_field_nt_per_m: (f64, f64),
    /// `|G b̂ − (b̂ᵀ G b̂) b̂|`: how fast the magnitude changes across the field,
    /// nT/m, and its σ.
    pub across_field_nt_per_m: (f64, f64),
    /// Per sensor other than the base, in the order of the instrument:
    /// `(index, d_k, E_k)`, the calibration's offset (nT) and reading-matrix
    /// error relative to the base sensor.
    pub errors: Vec<(usize, Vector3<f64>, Matrix3<f64>)>,
    /// χ²/dof of the fit's whitened residuals (1 for noise alone).
    pub chi2_per_dof: f64,
    pub windows: usize,
    /// `G`'s five independent entries (`xx, xy, xz, yy, yz`) and their covariance.
    pub params: [f64; G_PARAMS],
    pub covariance: nalgebra::SMatrix<f64, G_PARAMS, G_PARAMS>,
    /// Each window's attitude in the field-aligned lab frame, `R_w`.
    pub attitudes: Vec<Rotation3<f64>>,
    /// How much the gradient lowers the fit's χ² (against the fit without one).
    pub chi2_improvement: f64,
    /// Windows in the fit (each with its own angle).
    pub fitted_windows: usize,
}

impl SiteGradient {
    /// The calibration-file form.
    pub fn to_calibration(&self, applied: bool) -> magpipe_schemas::calibration::SiteGradientResult {
        use magpipe_schemas::calibration::Param;
        let g = &self.gradient_nt_per_m;
        magpipe_schemas::calibration::SiteGradientResult {
            along_field_nt_per_m: Param::estimate(self.along_field_nt_per_m.0, self.along_field_nt_per_m.1, None),
            across_field_nt_per_m: Param::estimate(self.across_field_nt_per_m.0, self.across_field_nt_per_m.1, None),
            tensor_field_frame_nt_per_m: std::array::from_fn(|i| std::array::from_fn(|j| g[(i, j)])),
            chi2_per_dof: self.chi2_per_dof,
            windows: self.windows as u32,
            chi2_improvement: self.chi2_improvement,
            chi2_improvement_needed: significant_improvement(self.fitted_windows),
            applied,
        }
    }

    /// Window `w`'s gradient in the platform frame, `R_wᵀ G R_w`, for `G`'s
    /// entries `params` (the fitted ones, or others to carry their σ).
    pub fn window_gradient(&self, w: usize, params: &[f64; G_PARAMS]) -> Matrix3<f64> {
        let r = self.attitudes[w].matrix();
        r.transpose() * tensor(params) * r
    }
}

/// Parameters: `G` (5), `φ_w` (one per window), then per other sensor
/// `d_k` (3) and `E_k` (9, row-major).
const G_PARAMS: usize = 5;
const SENSOR_PARAMS: usize = 12;
/// Windows the fit starts from.
const STARTS: usize = 6;
/// Windows fitted at most.
const MAX_FIT_WINDOWS: usize = 80;
/// Linear solves and angle searches in turn, at most.
const MAX_ALTERNATIONS: usize = 50;
/// Angles of the coarse grid each window's angle starts from.
const ANGLE_GRID: usize = 36;

/// `G` of the state's first entries.
fn tensor_of(x: &[f64]) -> Matrix3<f64> {
    tensor(&std::array::from_fn(|i| x[i]))
}

struct Problem {
    windows: Vec<Window>,
    /// `R_w` with `φ_w = 0`: takes the base's field direction to `z`.
    to_field: Vec<Rotation3<f64>>,
    others: Vec<usize>,
    base: usize,
    baselines_m: Vec<Vector3<f64>>,
}

impl Problem {
    /// The symmetric traceless tensor that best explains window `w`'s
    /// differences alone, in its field-aligned frame (`φ = 0`).
    fn window_tensor(&self, w: usize) -> [f64; G_PARAMS] {
        let r = self.to_field[w];
        let rows = 3 * self.others.len();
        let mut a = nalgebra::DMatrix::zeros(rows, G_PARAMS);
        let mut y = nalgebra::DVector::zeros(rows);
        for (i, &k) in self.others.iter().enumerate() {
            let d = r * (self.windows[w].mean_nt[k] - self.windows[w].mean_nt[self.base]);
            let dp = r * self.baselines_m[i];
            for c in 0..G_PARAMS {
                let mut unit = [0.0; G_PARAMS];
                unit[c] = 1.0;
                let column = tensor(&unit) * dp;
                for row in 0..3 {
                    a[(3 * i + row, c)] = column[row];
                }
            }
            for row in 0..3 {
                y[3 * i + row] = d[row];
            }
        }
        let solved = a.svd(true, true).solve(&y, 1e-12).unwrap_or_else(|_| nalgebra::DVector::zeros(G_PARAMS));
        std::array::from_fn(|c| solved[c])
    }

    fn attitude(&self, w: usize, phi: f64) -> Rotation3<f64> {
        Rotation3::from_axis_angle(&Vector3::z_axis(), phi) * self.to_field[w]
    }

    /// Whitened residuals of window `w` for sensor slot `i`.
    fn window_residual(&self, x: &[f64], w: usize, i: usize) -> Vector3<f64> {
        let win = &self.windows[w];
        let r = self.attitude(w, x[G_PARAMS + w]);
        let g = r.matrix().transpose() * tensor_of(x) * r.matrix();
        let o = G_PARAMS + self.windows.len() + SENSOR_PARAMS * i;
        let d = Vector3::new(x[o], x[o + 1], x[o + 2]);
        let e = Matrix3::from_row_slice(&x[o + 3..o + SENSOR_PARAMS]);
        let k = self.others[i];
        let b = win.mean_nt[self.base];
        let measured = win.mean_nt[k] - b;
        let sigma = win.sigma_nt[k].hypot(win.sigma_nt[self.base]).max(1e-6);
        (measured - g * self.baselines_m[i] - d - e * b) / sigma
    }

    fn residuals(&self, x: &DVector<f64>) -> DVector<f64> {
        let x = x.as_slice();
        let mut out = Vec::with_capacity(self.windows.len() * self.others.len() * 3);
        for w in 0..self.windows.len() {
            for i in 0..self.others.len() {
                out.extend(self.window_residual(x, w, i).iter());
            }
        }
        DVector::from_vec(out)
    }

    /// The fit with window `gauge`'s angle held at 0. The model is linear
    /// in everything but the angles, so it alternates: the rest by linear
    /// least squares with the angles held, then each window's angle for
    /// that (a grid: the cost is multimodal in it), until the cost settles;
    /// then a few Levenberg–Marquardt steps over everything, for the
    /// covariance. Starts from the gradient that explains that window alone.
    fn solve_from(&self, gauge: usize) -> Option<least_squares::Fit> {
        let nw = self.windows.len();
        let n = G_PARAMS + nw + self.others.len() * SENSOR_PARAMS;
        let mut x = vec![0.0; n];
        x[..G_PARAMS].copy_from_slice(&self.window_tensor(gauge));
        self.best_angles(&mut x, gauge);
        let mut cost = f64::INFINITY;
        for _ in 0..MAX_ALTERNATIONS {
            self.linear_solve(&mut x)?;
            self.best_angles(&mut x, gauge);
            let c = self.residuals(&DVector::from_column_slice(&x)).norm_squared();
            let settled = cost - c < 1e-6 * c;
            cost = c;
            if settled {
                break;
            }
        }
        let specs: Vec<ParamSpec> = (0..n)
            .map(|p| {
                let step = match p {
                    _ if p < G_PARAMS => 1e-3,
                    _ if p < G_PARAMS + nw => 1e-5,
                    _ if (p - G_PARAMS - nw) % SENSOR_PARAMS < 3 => 1e-3,
                    _ => 1e-8,
                };
                let spec = ParamSpec::new(format!("x{p}"), x[p], f64::INFINITY, step);
                if p == G_PARAMS + gauge { spec.fixed() } else { spec }
            })
            .collect();
        let options = Options { inflate_with_misfit: true, max_iterations: 5, step_tolerance: 1e-3 };
        least_squares::fit(&|v| self.residuals(v), &specs, options).ok()
    }

    /// `G`, `d_k` and `E_k` by linear least squares, the angles held.
    fn linear_solve(&self, x: &mut [f64]) -> Option<()> {
        let nw = self.windows.len();
        let first = G_PARAMS + nw;
        let cols = G_PARAMS + self.others.len() * SENSOR_PARAMS;
        let rows = nw * self.others.len() * 3;
        let mut a = nalgebra::DMatrix::zeros(rows, cols);
        let mut y = DVector::zeros(rows);
        for w in 0..nw {
            let win = &self.windows[w];
            let r = self.attitude(w, x[G_PARAMS + w]);
            let b = win.mean_nt[self.base];
            for (i, &k) in self.others.iter().enumerate() {
                let sigma = win.sigma_nt[k].hypot(win.sigma_nt[self.base]).max(1e-6);
                let row = 3 * (w * self.others.len() + i);
                for c in 0..G_PARAMS {
                    let mut unit = [0.0; G_PARAMS];
                    unit[c] = 1.0;
                    let column = r.matrix().transpose() * tensor(&unit) * r.matrix() * self.baselines_m[i];
                    for j in 0..3 {
                        a[(row + j, c)] = column[j] / sigma;
                    }
                }
                let o = G_PARAMS + SENSOR_PARAMS * i;
                for j in 0..3 {
                    a[(row + j, o + j)] = 1.0 / sigma;
                    for c in 0..3 {
                        a[(row + j, o + 3 + 3 * j + c)] = b[c] / sigma;
                    }
                    y[row + j] = (win.mean_nt[k][j] - b[j]) / sigma;
                }
            }
        }
        let normal = a.transpose() * &a;
        let solved = normal.cholesky()?.solve(&(a.transpose() * y));
        x[..G_PARAMS].copy_from_slice(&solved.as_slice()[..G_PARAMS]);
        x[first..].copy_from_slice(&solved.as_slice()[G_PARAMS..]);
        Some(())
    }

    /// The fit without a gradient: only the calibration's relative errors.
    fn solve_without_gradient(&self) -> Option<least_squares::Fit> {
        let first = G_PARAMS + self.windows.len();
        let n = first + self.others.len() * SENSOR_PARAMS;
        let specs: Vec<ParamSpec> = (0..n)
            .map(|p| {
                let step = if (p.max(first) - first) % SENSOR_PARAMS < 3 { 1e-3 } else { 1e-8 };
                let spec = ParamSpec::new(format!("x{p}"), 0.0, f64::INFINITY, step);
                if p < first { spec.fixed() } else { spec }
            })
            .collect();
        least_squares::fit(&|v| self.residuals(v), &specs, Options::default()).ok()
    }

    /// Each window's `φ` that fits it best with the rest of `x` held: the
    /// best of a coarse grid, then narrowed by golden sections.
    fn best_angles(&self, x: &mut [f64], gauge: usize) {
        for w in (0..self.windows.len()).filter(|&w| w != gauge) {
            let mut cost = |phi: f64| {
                x[G_PARAMS + w] = phi;
                (0..self.others.len()).map(|i| self.window_residual(x, w, i).norm_squared()).sum::<f64>()
            };
            let step = std::f64::consts::TAU / ANGLE_GRID as f64;
            let mut start = (f64::INFINITY, 0.0);
            for s in 0..ANGLE_GRID {
                let c = cost(s as f64 * step);
                if c < start.0 {
                    start = (c, s as f64 * step);
                }
            }
            let start = start.1;
            let (mut lo, mut hi) = (start - step, start + step);
            let ratio = (5f64.sqrt() - 1.0) / 2.0;
            while hi - lo > 1e-4 {
                let (m1, m2) = (hi - ratio * (hi - lo), lo + ratio * (hi - lo));
                if cost(m1) < cost(m2) {
                    hi = m2;
                } else {
                    lo = m1;
                }
            }
            x[G_PARAMS + w] = (lo + hi) / 2.0;
        }
    }
}

/// Fits eq. (17b) to the sweep's windows; `positions_m` are the sensors'
/// nominal positions. `None` with fewer windows than unknowns need, or
/// when the fit fails.
pub fn fit(windows: &[Window], base: usize, positions_m: &[Vector3<f64>]) -> Option<SiteGradient> {
    let others: Vec<usize> = (0..positions_m.len().min(N_SENSORS)).filter(|&k| k != base).collect();
    let baselines_m: Vec<Vector3<f64>> = others.iter().map(|&k| positions_m[k] - positions_m[base]).collect();
    let problem_of = |windows: &[Window]| Problem {
        windows: windows.to_vec(),
        to_field: windows
            .iter()
            .map(|w| Rotation3::rotation_between(&w.mean_nt[base], &Vector3::z()).unwrap_or_else(Rotation3::identity))
            .collect(),
        others: others.clone(),
        base,
        baselines_m: baselines_m.clone(),
    };
    // The fit's cost grows with the square of the windows (each angle is a
    // parameter): a long sweep is fitted on evenly spread windows, and every
    // window's angle then found for that gradient.
    let step = windows.len().div_ceil(MAX_FIT_WINDOWS).max(1);
    let chosen: Vec<Window> = windows.iter().step_by(step).cloned().collect();
    if chosen.len() * others.len() * 3 < 2 * (G_PARAMS + others.len() * SENSOR_PARAMS + chosen.len()) {
        return None;
    }
    let problem = problem_of(&chosen);
    // The angles about the field make the cost multimodal: start from
    // several windows, each in turn the one whose frame fixes the free angle.
    let starts = chosen.len().min(STARTS);
    let fitted = (0..starts)
        .filter_map(|i| problem.solve_from(i * chosen.len() / starts))
        .min_by(|a, b| a.chi2.total_cmp(&b.chi2))?;
    let without = problem.solve_without_gradient()?;
    let all = problem_of(windows);
    let fx = fitted.x.as_slice();
    let mut x: Vec<f64> = fx[..G_PARAMS].to_vec();
    x.resize(G_PARAMS + windows.len(), 0.0);
    x.extend_from_slice(&fx[G_PARAMS + chosen.len()..]);
    all.best_angles(&mut x, usize::MAX);
    let attitudes = (0..windows.len()).map(|w| all.attitude(w, x[G_PARAMS + w])).collect();
    let g = tensor_of(fitted.x.as_slice());
    let z = Vector3::z();
    let cov_g = fitted.covariance.view((0, 0), (G_PARAMS, G_PARAMS)).into_owned();
    let sigma_of = |f: &dyn Fn(&Matrix3<f64>) -> f64| {
        let mut jac = nalgebra::DVector::zeros(G_PARAMS);
        for p in 0..G_PARAMS {
            let mut up = fitted.x.as_slice()[..G_PARAMS].to_vec();
            let mut down = up.clone();
            up[p] += 1e-4;
            down[p] -= 1e-4;
            jac[p] = (f(&tensor_of(&up)) - f(&tensor_of(&down))) / 2e-4;
        }
        (jac.transpose() * &cov_g * &jac)[(0, 0)].max(0.0).sqrt()
    };
    let along = |g: &Matrix3<f64>| (z.transpose() * g * z)[(0, 0)];
    let across = |g: &Matrix3<f64>| {
        let v = g * z;
        v.x.hypot(v.y)
    };
    let errors = problem
        .others
        .iter()
        .enumerate()
        .map(|(i, &k)| {
            let o = G_PARAMS + chosen.len() + SENSOR_PARAMS * i;
            let x = fitted.x.as_slice();
            (k, Vector3::new(x[o], x[o + 1], x[o + 2]), Matrix3::from_row_slice(&x[o + 3..o + SENSOR_PARAMS]))
        })
        .collect();
    Some(SiteGradient {
        params: std::array::from_fn(|i| fx[i]),
        covariance: nalgebra::SMatrix::from_fn(|i, j| cov_g[(i, j)]),
        chi2_improvement: without.chi2 - fitted.chi2,
        fitted_windows: chosen.len(),
        attitudes,
        gradient_nt_per_m: g,
        along_field_nt_per_m: (along(&g), sigma_of(&along)),
        across_field_nt_per_m: (across(&g), sigma_of(&across)),
        errors,
        chi2_per_dof: fitted.chi2 / fitted.dof,
        windows: windows.len(),
    })
}

/// What the site gradient changes in a calibration (eqs. 17b–17c).
#[derive(Debug, Clone)]
pub struct SiteCorrection {
    pub fit: SiteGradient,
    /// Whether the gradient is there beyond doubt and was taken out; when
    /// not, the fields below are the calibration as it was.
    pub applied: bool,
    /// Each sensor's pre-calibration with its reference moved from where
    /// it was read to the sensor (eq. 17c).
    pub precal: Vec<TriangularCorrection>,
    /// What the gradient's σ adds to each pre-calibration's covariance.
    pub precal_covariance: Vec<Matrix9>,
    /// The raw sums with the gradient's part of each window taken out of the
    /// rotation fit.
    pub sweep: SweepAccumulator,
}

/// How much a gradient must lower the fit's χ² to be taken out, for
/// `windows` fitted: each window's free angle lets a gradient fit some of
/// the noise even where there is none (on the uniform `paper-bench`,
/// Δχ² 294 over 75 windows), so the bar is ten times the parameters the
/// gradient brings (`paper-bench-harsh`'s 2 nT/m: 17 066 over 60).
pub fn significant_improvement(windows: usize) -> f64 {
    10.0 * (windows + G_PARAMS) as f64
}

/// Per sensor, the gradient's field at it minus at the base, nT.
type Differences = [Vector3<f64>; N_SENSORS];

/// Step of `G` for the derivatives that carry its σ, nT/m.
const G_STEP_NT_PER_M: f64 = 0.01;

/// The site gradient from a sweep's raw sums and windows and each sensor's
/// pre-calibration, and what it changes: `reference_m` is where the
/// reference magnitude was read (the scalar sensor; `None` for a constant
/// magnitude, referred to the array's centre). `None` when the sweep has
/// too few windows of still attitude to fit it, or a fit fails.
pub fn correct(
    raw_sweep: &SweepAccumulator,
    precal: &[TriangularCorrection],
    base: usize,
    positions_m: &[Vector3<f64>],
    reference_m: Option<Vector3<f64>>,
) -> Option<SiteCorrection> {
    let raw = raw_sweep.windows();
    let n = positions_m.len().min(N_SENSORS).min(precal.len());
    if n < 3 || base >= n {
        return None;
    }
    // Each window in the platform frame through the sweep's own rotations.
    let mut rotations = vec![Matrix3::identity(); N_SENSORS];
    for (k, r) in rotations.iter_mut().enumerate().take(n) {
        if k != base {
            *r = *raw_sweep.solve_given(k, &precal[k], &precal[base])?.rotation.matrix();
        }
    }
    let platform: Vec<Window> = raw
        .iter()
        .map(|w| Window {
            mean_nt: std::array::from_fn(|k| {
                if k < n { rotations[k] * precal[k].apply(&w.mean_nt[k]) } else { w.mean_nt[k] }
            }),
            ..w.clone()
        })
        .collect();
    let fit = fit(&platform, base, &positions_m[..n])?;
    if fit.chi2_improvement < significant_improvement(fit.fitted_windows) {
        // A gradient the sweep cannot tell from zero: taking out its noise
        // would only add it to the calibration.
        return Some(SiteCorrection {
            fit,
            applied: false,
            precal: precal.to_vec(),
            precal_covariance: vec![Matrix9::zeros(); n],
            sweep: raw_sweep.clone(),
        });
    }
    let reference = reference_m.unwrap_or_else(|| positions_m[..n].iter().sum::<Vector3<f64>>() / n as f64);
    // For G's entries `g`: each window's field difference from the base at
    // every sensor, and each sensor's pre-calibration with its reference
    // moved by `(G_w b̂_w)·(p_k − p_ref)`.
    let build = |g: &[f64; G_PARAMS]| -> Option<(Vec<Differences>, Vec<TriangularCorrection>)> {
        let mut differences = Vec::with_capacity(raw.len());
        let mut shifted: Vec<Vec<ShiftedWindow>> = vec![Vec::with_capacity(raw.len()); n];
        for (w, (rw, pw)) in raw.iter().zip(&platform).enumerate() {
            let gw = fit.window_gradient(w, g);
            let grad_magnitude = gw * pw.mean_nt[base].normalize();
            differences.push(std::array::from_fn(|k| {
                if k < n { gw * (positions_m[k] - positions_m[base]) } else { Vector3::zeros() }
            }));
            for (k, s) in shifted.iter_mut().enumerate() {
                s.push(ShiftedWindow {
                    z_nt: rw.mean_nt[k],
                    frames: rw.frames as f64,
                    reference_nt: pw.mean_nt[k].norm(),
                    shift_nt: grad_magnitude.dot(&(positions_m[k] - reference)),
                });
            }
        }
        let moved = (0..n).map(|k| reference_shift(&precal[k], &shifted[k])).collect::<Option<Vec<_>>>()?;
        Some((differences, moved))
    };
    let (differences, moved) = build(&fit.params)?;
    // σ of G carried into the pre-calibrations by central differences along
    // each entry. Not into the rotations: G's error and theirs come from the
    // same windows, and on `paper-bench-harsh` (100 runs) their RMS/σ is
    // 0.79–1.14 without it, 0.67–0.92 with it.
    let mut precal_jac = vec![nalgebra::SMatrix::<f64, 9, G_PARAMS>::zeros(); n];
    for p in 0..G_PARAMS {
        let (mut up, mut down) = (fit.params, fit.params);
        up[p] += G_STEP_NT_PER_M;
        down[p] -= G_STEP_NT_PER_M;
        let (_, mu) = build(&up)?;
        let (_, md) = build(&down)?;
        for k in 0..n {
            let column = (Vector9::from(mu[k].x) - Vector9::from(md[k].x)) / (2.0 * G_STEP_NT_PER_M);
            precal_jac[k].set_column(p, &column);
        }
    }
    let precal_covariance = precal_jac.iter().map(|j| j * fit.covariance * j.transpose()).collect();
    Some(SiteCorrection {
        applied: true,
        sweep: raw_sweep.with_gradient(differences),
        precal: moved,
        precal_covariance,
        fit,
    })
}
