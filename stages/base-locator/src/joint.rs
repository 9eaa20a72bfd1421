//! The whole-turn fit (docs/method.md §5, **Project**): one state for the whole
//! turn — dipole position, base-sensor lever arm, dipole direction and
//! moment, azimuth zero, the base sensor's tilt, the rotation axis' tilt,
//! the Earth field with its drift and the site gradient (docs/method.md
//! eq. 13a), and each stop's setting error — fitted to the base
//! sensor's source field (slopes) and Earth field (intercepts) at every stop,
//! with Gaussian priors from the instrument file.
//!
//! **Gauge.** Three motions of the whole set-up change no reading, so the
//! fit fixes them by definition of the bench frame:
//!
//! * turning platform, dipole and Earth field together about the rotation
//!   axis: the tangential component of the base sensor's lever arm is held
//!   at its nominal value, i.e. the platform's heading on the turntable is
//!   *defined* by the bearing of the base sensor from the rotation axis
//!   (with the base sensor on the axis, lever under 1 cm, the azimuth zero is
//!   held instead);
//! * sliding the rotation centre along the axis: the lever's vertical
//!   component is held (the bench frame's origin is level with the base
//!   sensor's nominal height);
//! * tilting the axis together with dipole and Earth field: magnetic data do
//!   not see gravity, so the axis tilt is held at zero and the bench frame's
//!   z is the rotation axis.
//!
//! A common offset of all setting errors is the same motion as turning
//! dipole and Earth field; their zero-mean prior decides it.
//!
//! **Gradient and tilt.** Across the base sensor's circle the gradient's
//! isotropic horizontal part `(G_nn + G_ee)/2` adds a field that turns with
//! the table, along the lever — in the intercepts the same as a tilt of the
//! base sensor (which turns the vertical Earth field into that direction),
//! the vertical harmonic taken up by `G_nd`, `G_ed`. The turn cannot tell
//! them apart; the sweep's magnitude gradient along the field can
//! ([`JointConfig::gradient_along_field`]), and only with it is the
//! gradient in the state.

use magpipe_physics::least_squares::{self, Fit, LsqError, Options, ParamSpec, whitener};
use magpipe_schemas::calibration::{BENCH_PARAMS, Param, ParamGroup, ParamStatus};
use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

use crate::geometry::{Geometry, LeverBasis, Nominal, index};
use crate::reduction::CalibratedStop;

/// Prior standard deviations of the whole-turn fit.
#[derive(Debug, Clone, PartialEq)]
pub struct Priors {
    pub dipole_position_m: f64,
    pub lever_m: f64,
    pub direction_rad: f64,
    /// Relative, of the nominal moment (the coil current's accuracy).
    pub moment_rel: f64,
    /// Azimuth zero and base tilts.
    pub orientation_rad: f64,
    pub axis_tilt_rad: f64,
    /// Setting error of each stop.
    pub azimuth_setting_rad: f64,
    /// Earth field prior mean (lab frame) and σ; `None`: the first stop's
    /// intercept turned by the nominal azimuth, σ 10⁵ nT (free).
    pub earth_ned_nt: Option<(Vector3<f64>, f64)>,
    /// Each component of the site gradient, about zero, nT/m. Wide: the
    /// turn measures the gradient itself (eq. 13a).
    pub gradient_nt_per_m: f64,
    /// The moment's drift, about zero, per second (eq. 13b). Wide: the
    /// turn's last stop repeats its first.
    pub moment_drift_rel_per_s: f64,
}

impl Priors {
    /// The bench's stated accuracies from the instrument file, defaults for
    /// the rest.
    pub fn from_instrument(inst: &magpipe_schemas::instrument::Instrument) -> Self {
        let b = &inst.bench;
        Self {
            dipole_position_m: b.dipole_position_sigma_m,
            moment_rel: b.moment_sigma_rel,
            azimuth_setting_rad: b.azimuth_sigma_deg.to_radians(),
            ..Self::default()
        }
    }
}

impl Default for Priors {
    fn default() -> Self {
        Self {
            dipole_position_m: 0.05,
            lever_m: 0.01,
            direction_rad: 2f64.to_radians(),
            moment_rel: 1e-3,
            orientation_rad: 5f64.to_radians(),
            axis_tilt_rad: 1f64.to_radians(),
            azimuth_setting_rad: 0.05f64.to_radians(),
            earth_ned_nt: None,
            gradient_nt_per_m: 20.0,
            moment_drift_rel_per_s: 1e-5,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct JointConfig {
    pub priors: Priors,
    /// Added to each intercept component's variance: what the Earth model
    /// (a uniform gradient, drifting linearly) does not describe — the
    /// field's curvature across the base sensor's circle, a non-linear
    /// drift — nT.
    pub earth_model_sigma_nt: f64,
    /// The site gradient of the field's magnitude along the field,
    /// `b̂ᵀ G b̂`, measured elsewhere (the sweep, docs/method.md eq. 17b),
    /// and its σ, nT/m. With it the gradient is in the state (eq. 13a);
    /// without, it is held at zero: the turn alone cannot tell its isotropic
    /// part from the base sensor's tilt, and a free gradient would cost the
    /// tilt nine tenths of its precision.
    pub gradient_along_field: Option<(f64, f64)>,
}

impl JointConfig {
    pub fn from_instrument(inst: &magpipe_schemas::instrument::Instrument) -> Self {
        Self {
            priors: Priors::from_instrument(inst),
            earth_model_sigma_nt: inst.bench.field_model_sigma_nt,
            gradient_along_field: None,
        }
    }
}

impl Default for JointConfig {
    fn default() -> Self {
        Self { priors: Priors::default(), earth_model_sigma_nt: 0.5, gradient_along_field: None }
    }
}

/// A stop as the fit sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct StopInput {
    pub azimuth_deg: f64,
    /// Mean time of the stop's frames, s.
    pub t_mean_s: f64,
    pub base: CalibratedStop,
}

/// The whole-turn result.
#[derive(Debug, Clone)]
pub struct JointFit {
    pub fit: Fit,
    pub params: Vec<ParamSpec>,
    pub basis: LeverBasis,
    pub nominal: Nominal,
    pub azimuths_deg: Vec<f64>,
    /// Reference time of the Earth drift (the first stop's mean time), s.
    pub t_ref_s: f64,
    pub(crate) stops: Vec<StopInput>,
    pub(crate) cfg: JointConfig,
    /// The field model's σ the fit weighted the intercepts with: what the
    /// intercepts show, at most the configured one (eq. 13c), nT.
    pub field_model_sigma_nt: f64,
}

fn specs(nominal: &Nominal, stops: &[StopInput], cfg: &JointConfig) -> (Vec<ParamSpec>, LeverBasis) {
    let priors = &cfg.priors;
    use index::*;
    let lever = nominal.lever_m();
    let basis = LeverBasis::new(&lever);
    let on_axis = Vector3::new(lever.x, lever.y, 0.0).norm() < 0.01;
    let earth = priors.earth_ned_nt.unwrap_or_else(|| {
        let s = &stops[0];
        let r = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), s.azimuth_deg.to_radians());
        (r * s.base.intercept, 1e5)
    });
    let (d, sd) = (nominal.dipole_m, priors.dipole_position_m);
    let mut p = vec![
        ParamSpec::new(BENCH_PARAMS[0], d.x, sd, 1e-5),
        ParamSpec::new(BENCH_PARAMS[1], d.y, sd, 1e-5),
        ParamSpec::new(BENCH_PARAMS[2], d.z, sd, 1e-5),
        ParamSpec::new("lever_radial_m", lever.dot(&basis.u), priors.lever_m, 1e-6),
        ParamSpec::new("lever_tangential_m", lever.dot(&basis.v), priors.lever_m, 1e-6),
        ParamSpec::new(BENCH_PARAMS[5], lever.z, priors.lever_m, 1e-6),
        ParamSpec::new(BENCH_PARAMS[6], nominal.declination_rad, priors.direction_rad, 1e-7),
        ParamSpec::new(BENCH_PARAMS[7], nominal.inclination_rad, priors.direction_rad, 1e-7),
        ParamSpec::new(BENCH_PARAMS[8], nominal.moment_am2, priors.moment_rel * nominal.moment_am2, 1e-5),
        ParamSpec::new(BENCH_PARAMS[9], 0.0, priors.orientation_rad, 1e-7),
        ParamSpec::new(BENCH_PARAMS[10], 0.0, priors.orientation_rad, 1e-7),
        ParamSpec::new(BENCH_PARAMS[11], 0.0, priors.orientation_rad, 1e-7),
        ParamSpec::new(BENCH_PARAMS[12], 0.0, priors.axis_tilt_rad, 1e-7),
        ParamSpec::new(BENCH_PARAMS[13], 0.0, priors.axis_tilt_rad, 1e-7),
        ParamSpec::new(BENCH_PARAMS[14], earth.0.x, earth.1, 1e-3),
        ParamSpec::new(BENCH_PARAMS[15], earth.0.y, earth.1, 1e-3),
        ParamSpec::new(BENCH_PARAMS[16], earth.0.z, earth.1, 1e-3),
    ];
    // A drift of up to about 0.1 nT/s.
    for name in &BENCH_PARAMS[EARTH_DRIFT..GRADIENT] {
        p.push(ParamSpec::new(*name, 0.0, 0.1, 1e-6));
    }
    for name in &BENCH_PARAMS[GRADIENT..MOMENT_DRIFT] {
        p.push(ParamSpec::new(*name, 0.0, priors.gradient_nt_per_m, 1e-4));
    }
    p.push(ParamSpec::new(BENCH_PARAMS[MOMENT_DRIFT], 0.0, priors.moment_drift_rel_per_s, 1e-10));
    let hold = if on_axis { AZIMUTH_ZERO } else { LEVER_TANGENTIAL };
    for i in [hold, LEVER_Z, AXIS_TILT_N, AXIS_TILT_E] {
        p[i] = p[i].clone().fixed();
    }
    // Held at zero without the sweep's measurement, and for a base sensor
    // on the axis, whose readings it does not change.
    if on_axis || cfg.gradient_along_field.is_none() {
        for s in &mut p[GRADIENT..MOMENT_DRIFT] {
            *s = s.clone().fixed();
        }
    }
    for (k, _) in stops.iter().enumerate() {
        p.push(ParamSpec::new(format!("azimuth_error_{k}_rad"), 0.0, priors.azimuth_setting_rad, 1e-7));
    }
    (p, basis)
}

/// Whitened residuals of state `x`: slopes, then intercepts, stop by stop;
/// then the gradient along the field against its measurement, when given.
fn residuals(
    x: &DVector<f64>,
    stops: &[StopInput],
    whiten: &[(Matrix3<f64>, Matrix3<f64>)],
    basis: &LeverBasis,
    nominal: &Nominal,
    along_field: Option<(f64, f64)>,
) -> DVector<f64> {
    let g = Geometry::from_state(x, basis, nominal);
    let base_p = nominal.base_position_m;
    let t_ref_s = stops[0].t_mean_s;
    let mut r = DVector::zeros(6 * stops.len() + usize::from(along_field.is_some()));
    if let Some((measured, sigma)) = along_field {
        let b = g.earth_nt.normalize();
        r[6 * stops.len()] = ((b.transpose() * g.gradient_nt_per_m * b)[0] - measured) / sigma;
    }
    for (k, s) in stops.iter().enumerate() {
        let psi = s.azimuth_deg.to_radians() + x[index::GLOBAL + k];
        let slope = whiten[k].0 * (g.source_field(psi, s.t_mean_s - t_ref_s, &base_p) - s.base.slope);
        let earth = whiten[k].1 * (g.earth_field(psi, s.t_mean_s - t_ref_s) - s.base.intercept);
        r.rows_mut(6 * k, 3).copy_from(&slope);
        r.rows_mut(6 * k + 3, 3).copy_from(&earth);
    }
    r
}

fn whiteners(stops: &[StopInput], field_model_sigma_nt: f64) -> Vec<(Matrix3<f64>, Matrix3<f64>)> {
    let em2 = field_model_sigma_nt.powi(2);
    stops
        .iter()
        .map(|s| (whitener(&s.base.slope_cov), whitener(&(s.base.intercept_cov + Matrix3::identity() * em2))))
        .collect()
}

/// Fits the whole turn to the base sensor's stops, the intercepts weighted
/// with the field model's σ they show (eq. 13c).
pub fn fit(nominal: &Nominal, stops: &[StopInput], cfg: &JointConfig) -> Result<JointFit, LsqError> {
    let mut f = fit_at(nominal, stops, cfg, cfg.earth_model_sigma_nt)?;
    // Weighted with less, the intercepts are fitted closer and show less
    // again: one step from the stated σ stops well above the fixed point
    // (over 12 exact-field sessions 0.31 nT from a stated 1 nT, against
    // 0.03 after the refits).
    for _ in 0..MAX_FIELD_MODEL_REFITS {
        let shown = f.field_model_sigma_shown();
        if (shown - f.field_model_sigma_nt).abs() <= FIELD_MODEL_TOLERANCE * cfg.earth_model_sigma_nt {
            break;
        }
        f = fit_at(nominal, stops, cfg, shown)?;
    }
    Ok(f)
}

const MAX_FIELD_MODEL_REFITS: usize = 6;
/// Of the configured σ: far inside what a turn's few intercepts can tell.
const FIELD_MODEL_TOLERANCE: f64 = 0.05;

fn fit_at(
    nominal: &Nominal,
    stops: &[StopInput],
    cfg: &JointConfig,
    field_model_sigma_nt: f64,
) -> Result<JointFit, LsqError> {
    let (params, basis) = specs(nominal, stops, cfg);
    let whiten = whiteners(stops, field_model_sigma_nt);
    let model = |x: &DVector<f64>| residuals(x, stops, &whiten, &basis, nominal, cfg.gradient_along_field);
    let fit = least_squares::fit(&model, &params, Options { inflate_with_misfit: true, ..Options::default() })?;
    Ok(JointFit {
        field_model_sigma_nt,
        fit,
        params,
        basis,
        nominal: nominal.clone(),
        azimuths_deg: stops.iter().map(|s| s.azimuth_deg).collect(),
        t_ref_s: stops[0].t_mean_s,
        stops: stops.to_vec(),
        cfg: cfg.clone(),
    })
}

impl JointFit {
    pub fn geometry(&self) -> Geometry {
        Geometry::from_state(&self.fit.x, &self.basis, &self.nominal)
    }

    /// Time of stop `k` from the first, s.
    pub fn dt_s(&self, k: usize) -> f64 {
        self.stops[k].t_mean_s - self.t_ref_s
    }

    /// The true turntable angle of stop `k` (encoder plus fitted setting error), rad.
    pub fn psi_rad(&self, x: &DVector<f64>, k: usize) -> f64 {
        self.azimuths_deg[k].to_radians() + x[index::GLOBAL + k]
    }

    /// The calibration-file form of the global parameters (lever arm back in
    /// turntable x/y).
    pub fn to_group(&self) -> ParamGroup {
        let f = &self.fit;
        let mut g = ParamGroup::new();
        let param = |i: usize| {
            let p = &self.params[i];
            Param {
                value: f.x[i],
                sigma: Some(f.sigma[i]),
                estimability: f.estimability[i],
                status: if p.free { ParamStatus::Estimated } else { ParamStatus::Fixed },
            }
        };
        for (i, name) in BENCH_PARAMS.iter().enumerate() {
            if i != index::LEVER_RADIAL && i != index::LEVER_TANGENTIAL {
                g.insert(name.to_string(), param(i));
            }
        }
        // lever_xy = u·radial + v·tangential; covariance by the same map.
        let (u, v) = (self.basis.u, self.basis.v);
        let c = |a: usize, b: usize| f.covariance[(a, b)];
        let (rr, rt, tt) = (c(3, 3), c(3, 4), c(4, 4));
        for (axis, name) in [(0, BENCH_PARAMS[3]), (1, BENCH_PARAMS[4])] {
            let value = u[axis] * f.x[3] + v[axis] * f.x[4];
            let var = u[axis] * u[axis] * rr + 2.0 * u[axis] * v[axis] * rt + v[axis] * v[axis] * tt;
            let along_fixed = v[axis].abs() > 0.5 && !self.params[4].free;
            g.insert(
                name.to_string(),
                Param {
                    value,
                    sigma: Some(var.max(0.0).sqrt()),
                    estimability: None,
                    status: if along_fixed { ParamStatus::Fixed } else { ParamStatus::Estimated },
                },
            );
        }
        g
    }

    /// The Cramér–Rao bound of the whole state at `x_true` (priors
    /// included): `(JᵀJ + P₀⁻¹)⁻¹` with the Jacobian taken there, for the
    /// noise the stops carry. Entries of fixed parameters are zero.
    pub fn cramer_rao(&self, x_true: &DVector<f64>) -> Option<DMatrix<f64>> {
        let (j, free) = self.whitened_jacobian(x_true);
        let mut info = j.tr_mul(&j);
        for (a, &i) in free.iter().enumerate() {
            let s = self.params[i].prior_sigma;
            if s.is_finite() {
                info[(a, a)] += 1.0 / (s * s);
            }
        }
        let inv = info.try_inverse()?;
        let mut out = DMatrix::zeros(self.params.len(), self.params.len());
        for (a, &i) in free.iter().enumerate() {
            for (b, &k) in free.iter().enumerate() {
                out[(i, k)] = inv[(a, b)];
            }
        }
        Some(out)
    }

    /// The state vector of a truth calibration's bench section (the lever
    /// arm back in radial/tangential form, setting errors per stop).
    pub fn state_of(&self, joint: &ParamGroup, azimuth_errors_rad: &[f64]) -> Option<DVector<f64>> {
        let mut x = self.fit.x.clone();
        for (i, name) in BENCH_PARAMS.iter().enumerate() {
            if i == index::LEVER_RADIAL || i == index::LEVER_TANGENTIAL {
                continue;
            }
            if let Some(p) = joint.get(*name) {
                x[i] = p.value;
            }
        }
        let lever = nalgebra::Vector2::new(joint.get(BENCH_PARAMS[3])?.value, joint.get(BENCH_PARAMS[4])?.value);
        x[index::LEVER_RADIAL] = lever.x * self.basis.u.x + lever.y * self.basis.u.y;
        x[index::LEVER_TANGENTIAL] = lever.x * self.basis.v.x + lever.y * self.basis.v.y;
        for (k, e) in azimuth_errors_rad.iter().enumerate().take(self.stops.len()) {
            x[index::GLOBAL + k] = *e;
        }
        Some(x)
    }

    /// The whitened residuals' Jacobian at `x` over the free parameters,
    /// and their indices.
    fn whitened_jacobian(&self, x: &DVector<f64>) -> (DMatrix<f64>, Vec<usize>) {
        let whiten = whiteners(&self.stops, self.field_model_sigma_nt);
        let along = self.cfg.gradient_along_field;
        let model = |x: &DVector<f64>| residuals(x, &self.stops, &whiten, &self.basis, &self.nominal, along);
        let steps: Vec<f64> = self.params.iter().map(|p| if p.free { p.step } else { 0.0 }).collect();
        let rows = 6 * self.stops.len() + usize::from(along.is_some());
        let free: Vec<usize> = (0..self.params.len()).filter(|&i| self.params[i].free).collect();
        (least_squares::numeric_jacobian(&model, x, &steps, rows).select_columns(&free), free)
    }

    /// `(JᵀJ + P₀⁻¹)⁻¹` over the `free` parameters: the covariance before
    /// the Birge ratio.
    fn unscaled_covariance(&self, free: &[usize]) -> DMatrix<f64> {
        self.fit.covariance.select_rows(free).select_columns(free) / self.fit.misfit_scale
    }

    /// The field model's σ the intercepts show (eq. 13c): the `s` at which
    /// their χ², `Σ eₖᵀ (Cₖ + s² I)⁻¹ eₖ` with this fit's residuals `eₖ`,
    /// equals their share of the redundancy, `Σ (1 − hᵢᵢ)` over the
    /// intercept rows of the hat matrix `H = J P Jᵀ`. Zero when the
    /// intercepts' own noise explains them; at most this fit's σ — a larger
    /// misfit is the whole model's, which the Birge ratio and the misfit
    /// warning take.
    fn field_model_sigma_shown(&self) -> f64 {
        let stated = self.field_model_sigma_nt;
        let (j, free) = self.whitened_jacobian(&self.fit.x);
        let jp = &j * self.unscaled_covariance(&free);
        let g = self.geometry();
        let mut redundancy = 0.0;
        let mut intercepts = Vec::with_capacity(self.stops.len());
        for (k, stop) in self.stops.iter().enumerate() {
            for c in 0..3 {
                let i = 6 * k + 3 + c;
                redundancy += 1.0 - jp.row(i).dot(&j.row(i));
            }
            let e = g.earth_field(self.psi_rad(&self.fit.x, k), self.dt_s(k)) - stop.base.intercept;
            intercepts.push((e, stop.base.intercept_cov));
        }
        let chi2 = |s: f64| -> Option<f64> {
            intercepts
                .iter()
                .map(|(e, c)| (c + Matrix3::identity() * (s * s)).try_inverse().map(|w| e.dot(&(w * e))))
                .sum()
        };
        let (Some(at_zero), Some(at_stated)) = (chi2(0.0), chi2(stated)) else { return stated };
        if at_zero <= redundancy {
            return 0.0;
        }
        if at_stated >= redundancy {
            return stated;
        }
        // χ²(s) falls with s: bisection to a thousandth of the stated σ.
        let (mut lo, mut hi) = (0.0, stated);
        while hi - lo > 1e-3 * stated {
            let mid = 0.5 * (lo + hi);
            match chi2(mid) {
                Some(c) if c > redundancy => lo = mid,
                Some(_) => hi = mid,
                None => return stated,
            }
        }
        0.5 * (lo + hi)
    }

    /// Adds `A C Aᵀ` to the covariance (eq. 13d): `A = −P Jᵀ D` is how the
    /// solution moves with parameters `c` of covariance `C` that the fit
    /// held, `D`'s column `j` the whitened residuals' change when the stops
    /// are `perturbed[j].0`, made with `c_j` moved by `perturbed[j].1` (no
    /// stops, or a zero step: a parameter without uncertainty).
    pub(crate) fn consider(&mut self, perturbed: &[(Vec<StopInput>, f64)], c: &nalgebra::SMatrix<f64, 9, 9>) {
        let whiten = whiteners(&self.stops, self.field_model_sigma_nt);
        let along = self.cfg.gradient_along_field;
        let r0 = residuals(&self.fit.x, &self.stops, &whiten, &self.basis, &self.nominal, along);
        let mut d = DMatrix::zeros(r0.len(), 9);
        for (j, (stops, step)) in perturbed.iter().enumerate().take(9) {
            if *step > 0.0 && stops.len() == self.stops.len() {
                let r = residuals(&self.fit.x, stops, &whiten, &self.basis, &self.nominal, along);
                d.set_column(j, &((r - &r0) / *step));
            }
        }
        let (j, free) = self.whitened_jacobian(&self.fit.x);
        let a = -(self.unscaled_covariance(&free) * j.transpose() * d);
        let c = DMatrix::from_fn(9, 9, |r, k| c[(r, k)]);
        let added = &a * c * a.transpose();
        for (x, &i) in free.iter().enumerate() {
            for (y, &k) in free.iter().enumerate() {
                self.fit.covariance[(i, k)] += added[(x, y)];
            }
            self.fit.sigma[i] = self.fit.covariance[(i, i)].max(0.0).sqrt();
        }
    }

    pub fn config(&self) -> &JointConfig {
        &self.cfg
    }

    /// The stops the fit used, in its order.
    pub fn stops(&self) -> &[StopInput] {
        &self.stops
    }

    /// The same fit without stop `k`: the geometry a held-out stop is
    /// predicted from (the closing check's leave-one-azimuth-out).
    pub fn without_stop(&self, k: usize) -> Result<JointFit, LsqError> {
        let mut stops = self.stops.clone();
        stops.remove(k);
        fit(&self.nominal, &stops, &self.cfg)
    }

    /// The turntable angle of a stop this fit did not use, from the base
    /// sensor's source and Earth fields there, with its σ (rad): the
    /// encoder reading plus a setting error under its prior.
    pub fn held_out_psi(&self, stop: &StopInput) -> Result<(f64, f64), LsqError> {
        let g = self.geometry();
        let (ws, wi) = whiteners(std::slice::from_ref(stop), self.field_model_sigma_nt)[0];
        let dt_s = stop.t_mean_s - self.t_ref_s;
        let base_p = self.nominal.base_position_m;
        let model = |x: &DVector<f64>| {
            let psi = stop.azimuth_deg.to_radians() + x[0];
            let mut r = DVector::zeros(6);
            r.rows_mut(0, 3).copy_from(&(ws * (g.source_field(psi, dt_s, &base_p) - stop.base.slope)));
            r.rows_mut(3, 3).copy_from(&(wi * (g.earth_field(psi, dt_s) - stop.base.intercept)));
            r
        };
        let spec = [ParamSpec::new("azimuth_error_rad", 0.0, self.cfg.priors.azimuth_setting_rad, 1e-7)];
        let f = least_squares::fit(&model, &spec, Options::default())?;
        Ok((stop.azimuth_deg.to_radians() + f.x[0], f.sigma[0]))
    }

    /// Covariance of the global parameters and setting errors (the whole state).
    pub fn covariance(&self) -> &DMatrix<f64> {
        &self.fit.covariance
    }
}
