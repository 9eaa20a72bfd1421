//! Stage 2's results as rows: the `stops` stream ([`StopRow`], one per stop
//! and sensor) and the `base` stream ([`BaseRow`], docs/outputs.md), and back.
//! The round trip copies every number, so a stage that rebuilds its input
//! from these rows computes exactly what it would have in one process.

use magpipe_physics::least_squares::{Fit, ParamSpec};
use magpipe_physics::sensor_model::TriangularCorrection;
use magpipe_schemas::Name;
use magpipe_schemas::frame::N_SENSORS;
use magpipe_schemas::solution::{BaseRow, StopRow, base_kind};
use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

use crate::BaseLocation;
use crate::geometry::{LeverBasis, Nominal};
use crate::joint::{JointConfig, JointFit, StopInput};
use crate::per_azimuth::AzimuthFix;
use crate::reduction::{SensorStop, StopData};

#[derive(Debug, thiserror::Error)]
pub enum RowsError {
    #[error("stream `{stream}`: {message}")]
    Invalid { stream: &'static str, message: String },
}

fn invalid(stream: &'static str, message: impl Into<String>) -> RowsError {
    RowsError::Invalid { stream, message: message.into() }
}

fn id_of(sensor_ids: &[String], k: usize) -> Name {
    Name::truncated(sensor_ids.get(k).map_or(&format!("s{}", k + 1)[..], |s| s.as_str()))
}

/// The stops as rows: stop by stop, every sensor slot of the frame.
pub fn stop_rows(stops: &[StopData], sensor_ids: &[String]) -> Vec<StopRow> {
    let mut rows = Vec::with_capacity(stops.len() * N_SENSORS);
    for (i, s) in stops.iter().enumerate() {
        for k in 0..N_SENSORS {
            let mut r = StopRow {
                seq: rows.len() as u64,
                sensor: id_of(sensor_ids, k),
                stop: i as u32,
                sensor_index: k as u32,
                azimuth_deg: s.azimuth_deg,
                t_start_s: s.t_start_s,
                t_mean_s: s.t_mean_s,
                stop_frames: s.frames,
                ..Default::default()
            };
            if let Some(Some(st)) = s.sensors.get(k) {
                r.frames_used = st.frames;
                r.moment_mean_am2 = st.mean_moment_am2;
                r.moment_sxx_am2sq = st.sxx;
                r.source_nt_per_am2 = st.slope.into();
                r.earth_nt = st.intercept.into();
                r.scatter_cov_nt2 = std::array::from_fn(|a| std::array::from_fn(|b| st.residual_cov[(a, b)]));
            }
            rows.push(r);
        }
    }
    rows
}

/// The stops back from their rows.
pub fn stops_from_rows(rows: &[StopRow]) -> Result<Vec<StopData>, RowsError> {
    let mut stops: Vec<StopData> = Vec::new();
    for r in rows {
        let i = r.stop as usize;
        if i == stops.len() {
            stops.push(StopData {
                azimuth_deg: r.azimuth_deg,
                t_start_s: r.t_start_s,
                t_mean_s: r.t_mean_s,
                frames: r.stop_frames,
                sensors: vec![None; N_SENSORS],
            });
        } else if i + 1 != stops.len() {
            return Err(invalid("stops", format!("row seq {}: stop {i} after stop {}", r.seq, stops.len() as i64 - 1)));
        }
        let k = r.sensor_index as usize;
        if k >= N_SENSORS {
            return Err(invalid("stops", format!("row seq {}: sensor_index {k} (at most {})", r.seq, N_SENSORS - 1)));
        }
        if r.frames_used > 0 {
            stops[i].sensors[k] = Some(SensorStop {
                frames: r.frames_used,
                sxx: r.moment_sxx_am2sq,
                mean_moment_am2: r.moment_mean_am2,
                slope: Vector3::from(r.source_nt_per_am2),
                intercept: Vector3::from(r.earth_nt),
                residual_cov: Matrix3::from_fn(|a, b| r.scatter_cov_nt2[a][b]),
            });
        }
    }
    Ok(stops)
}

fn opt(x: f64) -> Option<f64> {
    (!x.is_nan()).then_some(x)
}

impl BaseLocation {
    /// The `base` stream: azimuth fixes, the whole-turn parameters, their
    /// covariance, the residuals and one summary row.
    pub fn to_rows(&self) -> Vec<BaseRow> {
        let f = &self.joint.fit;
        let mut rows = Vec::new();
        let mut push = |mut r: BaseRow| {
            r.seq = rows.len() as u64;
            rows.push(r);
        };
        for (k, a) in self.per_azimuth.iter().enumerate() {
            push(BaseRow {
                kind: Name::truncated(base_kind::AZIMUTH),
                index: k as u32,
                index2: self.stop_indices.get(k).copied().unwrap_or(0) as u32,
                azimuth_deg: a.azimuth_deg,
                position_m: a.position_m.into(),
                correction_m: a.correction_m.into(),
                sigma_m: a.sigma_m.into(),
                residual_nt: a.residual_nt,
                iterations: a.iterations as u32,
                diverged: u32::from(a.diverged),
                ..Default::default()
            });
        }
        for (i, p) in self.joint.params.iter().enumerate() {
            push(BaseRow {
                kind: Name::truncated(base_kind::PARAM),
                name: Name::truncated(&p.name),
                index: i as u32,
                value: f.x[i],
                sigma: f.sigma[i],
                estimability: f.estimability[i].unwrap_or(f64::NAN),
                prior: p.prior,
                prior_sigma: p.prior_sigma,
                step: p.step,
                free: u32::from(p.free),
                ..Default::default()
            });
        }
        let n = self.joint.params.len();
        for i in 0..n {
            for j in 0..n {
                push(BaseRow {
                    kind: Name::truncated(base_kind::COVARIANCE),
                    name: Name::truncated(&self.joint.params[i].name),
                    index: i as u32,
                    index2: j as u32,
                    value: f.covariance[(i, j)],
                    ..Default::default()
                });
            }
        }
        for (i, r) in f.residuals.iter().enumerate() {
            push(BaseRow {
                kind: Name::truncated(base_kind::RESIDUAL),
                index: i as u32,
                value: *r,
                ..Default::default()
            });
        }
        let ((dec, inc), residual) = self.per_azimuth_direction;
        push(BaseRow {
            kind: Name::truncated(base_kind::FIT),
            value: f.chi2,
            sigma: self.joint.field_model_sigma_nt,
            dof: f.dof,
            misfit_scale: f.misfit_scale,
            t_ref_s: self.joint.t_ref_s,
            declination_rad: dec,
            inclination_rad: inc,
            residual_nt: residual,
            iterations: f.iterations as u32,
            converged: u32::from(f.converged),
            ..Default::default()
        });
        rows
    }

    /// Back from the `base` rows, with the stops they were fitted to (base
    /// sensor `base`, already pre-calibrated), the fit's configuration and
    /// the nominal bench.
    pub fn from_rows(
        rows: &[BaseRow],
        stops: &[StopData],
        base: usize,
        cfg: &JointConfig,
        nominal: &Nominal,
    ) -> Result<Self, RowsError> {
        let of = |kind: &'static str| rows.iter().filter(move |r| r.kind.as_str() == kind);
        let params: Vec<&BaseRow> = of(base_kind::PARAM).collect();
        let n = params.len();
        if params.iter().enumerate().any(|(i, r)| r.index as usize != i) || n == 0 {
            return Err(invalid("base", "the `param` rows are not numbered 0, 1, …"));
        }
        let mut covariance = DMatrix::zeros(n, n);
        let mut seen = 0usize;
        for r in of(base_kind::COVARIANCE) {
            let (i, j) = (r.index as usize, r.index2 as usize);
            if i >= n || j >= n {
                return Err(invalid(
                    "base",
                    format!("row seq {}: covariance entry ({i}, {j}) of {n} parameters", r.seq),
                ));
            }
            covariance[(i, j)] = r.value;
            seen += 1;
        }
        if seen != n * n {
            return Err(invalid("base", format!("{seen} covariance rows for {n} parameters ({} expected)", n * n)));
        }
        let residuals: Vec<f64> = of(base_kind::RESIDUAL).map(|r| r.value).collect();
        let fit_row = of(base_kind::FIT).next().ok_or_else(|| invalid("base", "no `fit` row"))?;
        let per_azimuth: Vec<AzimuthFix> = of(base_kind::AZIMUTH)
            .map(|r| AzimuthFix {
                azimuth_deg: r.azimuth_deg,
                position_m: Vector3::from(r.position_m),
                correction_m: Vector3::from(r.correction_m),
                sigma_m: Vector3::from(r.sigma_m),
                residual_nt: r.residual_nt,
                iterations: r.iterations as usize,
                diverged: r.diverged != 0,
            })
            .collect();
        let stop_indices: Vec<usize> = of(base_kind::AZIMUTH).map(|r| r.index2 as usize).collect();
        if let Some(&i) = stop_indices.iter().find(|&&i| i >= stops.len()) {
            return Err(invalid(
                "base",
                format!("an azimuth row names stop {i}; the stops stream has {}", stops.len()),
            ));
        }
        let identity = TriangularCorrection::identity();
        let mut inputs = Vec::with_capacity(stop_indices.len());
        for &i in &stop_indices {
            let st = stops[i].sensors.get(base).and_then(|o| o.as_ref()).ok_or_else(|| {
                invalid("base", format!("stop {i} was used by the whole turn but has no base-sensor row in `stops`"))
            })?;
            inputs.push(StopInput {
                azimuth_deg: stops[i].azimuth_deg,
                t_mean_s: stops[i].t_mean_s,
                base: st.calibrated(&identity),
            });
        }
        let fit = Fit {
            x: DVector::from_iterator(n, params.iter().map(|r| r.value)),
            covariance,
            sigma: DVector::from_iterator(n, params.iter().map(|r| r.sigma)),
            estimability: params.iter().map(|r| opt(r.estimability)).collect(),
            residuals: DVector::from_vec(residuals),
            chi2: fit_row.value,
            dof: fit_row.dof,
            misfit_scale: fit_row.misfit_scale,
            iterations: fit_row.iterations as usize,
            converged: fit_row.converged != 0,
        };
        let specs = params
            .iter()
            .map(|r| ParamSpec {
                name: r.name.to_string(),
                prior: r.prior,
                prior_sigma: r.prior_sigma,
                free: r.free != 0,
                step: r.step,
            })
            .collect();
        let joint = JointFit {
            fit,
            params: specs,
            basis: LeverBasis::new(&nominal.lever_m()),
            nominal: nominal.clone(),
            azimuths_deg: inputs.iter().map(|s| s.azimuth_deg).collect(),
            t_ref_s: fit_row.t_ref_s,
            stops: inputs,
            cfg: cfg.clone(),
            // Written before the field model's σ was estimated: the stated one.
            field_model_sigma_nt: if fit_row.sigma.is_finite() { fit_row.sigma } else { cfg.earth_model_sigma_nt },
        };
        Ok(BaseLocation {
            per_azimuth,
            per_azimuth_direction: ((fit_row.declination_rad, fit_row.inclination_rad), fit_row.residual_nt),
            joint,
            stop_indices,
        })
    }
}
