//! The Earth's field at the site: a constant vector or the World Magnetic
//! Model, plus an optional uniform gradient and a diurnal variation.

use std::path::Path;

use magpipe_physics::geomagnetic::{self as wmm, Site};
use nalgebra::{Matrix3, Vector3};

use crate::TwinError;
use crate::scenario::{EarthModel, EarthSpec};

/// `B(t, x) = B₀ (1 + a sin(2πt/P) / |B₀|) + G x`, lab frame (NED), nT.
#[derive(Debug, Clone, PartialEq)]
pub struct EarthField {
    pub b0_ned_nt: Vector3<f64>,
    pub gradient_nt_per_m: Matrix3<f64>,
    pub diurnal_amplitude_nt: f64,
    pub diurnal_period_s: f64,
}

impl EarthField {
    pub fn from_spec(spec: &EarthSpec, scenario: &Path) -> Result<Self, TwinError> {
        let b0 = match spec.model {
            EarthModel::Constant => Vector3::from(spec.field_ned_nt.unwrap_or_default()),
            EarthModel::Wmm => wmm_ned_nt(spec, scenario)?,
        };
        let g = spec.gradient_nt_per_m.map(|g| Matrix3::from_row_slice(&g.concat())).unwrap_or_else(Matrix3::zeros);
        Ok(Self {
            b0_ned_nt: b0,
            gradient_nt_per_m: g,
            diurnal_amplitude_nt: spec.diurnal_amplitude_nt,
            diurnal_period_s: spec.diurnal_period_s,
        })
    }

    /// The field at time `t_s` and lab position `x_ned_m`.
    pub fn field_nt(&self, t_s: f64, x_ned_m: &Vector3<f64>) -> Vector3<f64> {
        let scale = if self.diurnal_amplitude_nt != 0.0 {
            1.0 + self.diurnal_amplitude_nt * (2.0 * std::f64::consts::PI * t_s / self.diurnal_period_s).sin()
                / self.b0_ned_nt.norm()
        } else {
            1.0
        };
        self.b0_ned_nt * scale + self.gradient_nt_per_m * x_ned_m
    }
}

fn wmm_ned_nt(spec: &EarthSpec, scenario: &Path) -> Result<Vector3<f64>, TwinError> {
    let site = Site {
        latitude_deg: spec.latitude_deg.unwrap_or(0.0),
        longitude_deg: spec.longitude_deg.unwrap_or(0.0),
        altitude_m: spec.altitude_m.unwrap_or(0.0),
        date: spec.date.clone().unwrap_or_default(),
    };
    wmm::wmm_ned_nt(&site).map_err(|message| TwinError::Invalid {
        path: scenario.to_path_buf(),
        field: "earth".into(),
        message,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wmm_gives_a_plausible_field_at_moscow() {
        let spec = EarthSpec {
            model: EarthModel::Wmm,
            field_ned_nt: None,
            latitude_deg: Some(55.75),
            longitude_deg: Some(37.62),
            altitude_m: Some(150.0),
            date: Some("2026-06-01".into()),
            gradient_nt_per_m: None,
            diurnal_amplitude_nt: 0.0,
            diurnal_period_s: 86_400.0,
        };
        let e = EarthField::from_spec(&spec, Path::new("s.toml")).unwrap();
        let b = e.b0_ned_nt;
        // Moscow: |B| ≈ 53 µT, inclination ≈ 72°, declination ≈ 12° E (NOAA's published values).
        assert!((48_000.0..56_000.0).contains(&b.norm()), "{b}");
        let incl = (b.z / (b.x * b.x + b.y * b.y).sqrt()).atan().to_degrees();
        assert!((65.0..78.0).contains(&incl), "{incl}");
        let decl = b.y.atan2(b.x).to_degrees();
        assert!((9.0..15.0).contains(&decl), "{decl}");
        let bad = EarthSpec { date: Some("2026-13-01".into()), ..spec };
        assert!(EarthField::from_spec(&bad, Path::new("s.toml")).unwrap_err().to_string().contains("2026-13-01"));
    }

    #[test]
    fn gradient_and_diurnal_terms() {
        let e = EarthField {
            b0_ned_nt: Vector3::new(0.0, 0.0, 50_000.0),
            gradient_nt_per_m: Matrix3::new(1.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, -3.0),
            diurnal_amplitude_nt: 20.0,
            diurnal_period_s: 100.0,
        };
        let b = e.field_nt(25.0, &Vector3::new(1.0, 1.0, 1.0));
        assert!((b - Vector3::new(1.0, 2.0, 50_017.0)).norm() < 1e-9, "{b}");
    }
}
